"""LeRobot's CLIs from Python: the log goes to a file, the learner sees a summary worth reading."""

from pathlib import Path

import pytest

from course_lib.config import CourseConfig
from course_lib.lerobot_cli import run_lerobot_cli, summarize_log

# Lines as lerobot-record 0.6.1 prints them (shortened config dump), noise included.
RECORD_LOG = """\
/venv/lib/python3.12/site-packages/peft/import_utils.py:52: FutureWarning: Support for Transformers < 5.6 is deprecated in PEFT and will be removed in the next release, v1.0.
  warnings.warn(
WARNING:bitsandbytes.backends.cpu.ops:Failed to load CPU gemm_4bit_forward from kernels-community: No module named 'kernels'. Please make sure you already `pip install kernels` and the kernels >= 0.11.1
INFO 2026-12-15 21:25:42 t_record.py:369 {'dataset': {'fps': 30,
                          'num_episodes': 2}}
WARNING 2026-12-15 21:25:42 rd_input.py:388 Keyboard controls unavailable: no usable display (Wayland/headless) and stdin is not an interactive terminal.
INFO 2026-12-15 21:25:42 ls/utils.py:147 Recording episode 0
WARNING 2026-12-15 21:25:42 t_record.py:352 Record loop is running slower (10.4 Hz) than the target FPS (30 Hz). Dataset frames might be dropped.
WARNING 2026-12-15 21:25:43 t_record.py:352 Record loop is running slower (24.0 Hz) than the target FPS (30 Hz). Dataset frames might be dropped.
WARNING 2026-12-15 21:25:44 video_utils.py:1012 Encoder queue full for observation.images.front, dropped 1 frame(s). Consider using vcodec='auto'.
WARNING 2026-12-15 21:25:44 video_utils.py:1034 Episode finished with 3 dropped frame(s) for observation.images.front.
Map: 100%|██████████| 117/117 [00:00<00:00, 1595.97 examples/s]
INFO 2026-12-15 21:25:47 ls/utils.py:147 Recording episode 1
WARNING 2026-12-15 21:25:47 t_record.py:352 Record loop is running slower (10.1 Hz) than the target FPS (30 Hz). Dataset frames might be dropped.
[mp4 @ 0x56149287d400] Starting second pass: moving the moov atom to the beginning of the file
INFO 2026-12-15 21:25:51 ls/utils.py:147 Exiting
"""


def test_summary_counts_episodes_slow_loops_and_dropped_frames() -> None:
    summary = summarize_log(RECORD_LOG)
    assert summary.episodes == 2
    assert summary.slow_loop_warnings == 3 and summary.lowest_rate_hz == 10.1 and summary.target_rate_hz == 30
    assert summary.dropped_frames == 3


def test_summary_hides_noise_a_learner_cannot_act_on() -> None:
    summary = summarize_log(RECORD_LOG)
    assert summary.warnings == ["Keyboard controls unavailable: no usable display (Wayland/headless) and stdin is "
                                "not an interactive terminal."]
    assert summary.hidden_lines == 5  # PEFT (2 lines), bitsandbytes, the progress bar, the mp4 muxer


@pytest.fixture()
def config(tmp_path: Path) -> CourseConfig:
    return CourseConfig(workspace=tmp_path)


def test_run_keeps_the_full_log_and_prints_a_short_summary(config: CourseConfig) -> None:
    script = "import sys; sys.stderr.write(open(sys.argv[1]).read())"
    log_file = config.workspace / "record.txt"
    log_file.write_text(RECORD_LOG)
    run = run_lerobot_cli(["python", "-c", script, str(log_file)], config)
    assert run.log_path.parent == config.logs_dir
    assert RECORD_LOG in run.log_path.read_text()
    text = str(run)
    assert text.startswith("✓ python finished in") and "2 episode(s) recorded" in text
    assert "3 frame(s) dropped" in text and "3 'loop is running slower' warning(s), lowest 10.1 Hz of 30 Hz" in text
    assert "pip install kernels" not in text and "PEFT" not in text
    assert len(text.splitlines()) == 5
    assert "output" not in repr(run), "the notebook must not show the full log when it shows the object"


def test_run_passes_the_simulators_calibration_folder(config: CourseConfig) -> None:
    script = "import os; print(os.environ['HF_LEROBOT_CALIBRATION'])"
    assert run_lerobot_cli(["python", "-c", script], config).output.strip() == str(config.workspace / "calibration")


def test_a_failure_names_the_exit_status_and_the_log(config: CourseConfig) -> None:
    script = "import sys; print('pip install kernels'); print('the real problem'); sys.exit(3)"
    with pytest.raises(RuntimeError, match="exit 3") as error:
        run_lerobot_cli(["python", "-c", script], config)
    assert "the real problem" in str(error.value) and "pip install kernels" not in str(error.value)
    assert str(config.logs_dir) in str(error.value)


def test_rollouts_slow_loop_lines_are_counted_too() -> None:
    line = ("WARNING 2026-12-16 06:04:50 ollout.py:210 Record loop is running slower (22.5 Hz) than the target "
            "FPS (30.0 Hz). Dataset frames might be dropped and robot control might be unstable.")
    summary = summarize_log(line)
    assert (summary.slow_loop_warnings, summary.lowest_rate_hz, summary.target_rate_hz) == (1, 22.5, 30)
    assert not summary.warnings
