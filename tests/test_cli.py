"""What every course command line shares: a light start, one-line errors, exit status 2."""

import subprocess
import sys

import pytest

from course_lib import cli

CLI_MODULES = ("course_lib.train", "course_lib.evaluate", "course_lib.doctor", "course_lib.bench.__main__")
HEAVY_MODULES = ("torch", "lerobot", "mujoco", "transformers", "peft", "bitsandbytes")


def test_importing_the_clis_loads_nothing_heavy():
    """--help and argument errors must not wait 10-15 s for LeRobot and torch to import."""
    code = (f"import sys; import {', '.join(CLI_MODULES)}; "
            f"print([name for name in {HEAVY_MODULES!r} if name in sys.modules])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("module", ["course_lib.train", "course_lib.evaluate", "course_lib.doctor",
                                    "course_lib.bench"])
def test_help_is_clean(module):
    done = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "usage:" in done.stdout and done.stderr == ""


def test_a_user_error_is_one_line_and_a_bug_keeps_its_traceback(capsys, monkeypatch):
    def refuse(argv):
        raise FileNotFoundError("no dataset at /x: record one first")

    assert cli.run(refuse, []) == cli.USAGE_ERROR
    assert capsys.readouterr().err.splitlines()[0] == "error: no dataset at /x: record one first"
    with pytest.raises(FileNotFoundError):
        cli.run(refuse, ["--traceback"])
    monkeypatch.setenv("COURSE_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        cli.run(refuse, [])

    def bug(argv):
        raise KeyError("a bug in the course")

    with pytest.raises(KeyError):
        cli.run(bug, [])


def test_only_the_unactionable_startup_warnings_are_silenced(caplog):
    import logging
    import warnings

    cli.quiet_unactionable_warnings()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        cli.quiet_unactionable_warnings()  # inside catch_warnings, as a fresh process would be
        warnings.warn("Support for Transformers < 5.6 is deprecated in PEFT and will be removed", FutureWarning)
        warnings.warn("something a learner can fix", FutureWarning)
    assert [str(w.message) for w in caught] == ["something a learner can fix"]
    logger = logging.getLogger("bitsandbytes.backends.cpu.ops")
    with caplog.at_level(logging.WARNING):
        logger.warning("Failed to load CPU gemm_4bit_forward from kernels-community: No module named 'kernels'")
        logger.warning("another bitsandbytes warning")
    assert [record.getMessage() for record in caplog.records] == ["another bitsandbytes warning"]
