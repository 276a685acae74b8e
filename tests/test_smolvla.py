"""SmolVLA the LeRobot way on the course's tiny backbone: build, pretrain, LoRA, resume, load, bad input."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from dataset_fixtures import make_synthetic_dataset

from course_lib import train as training
from course_lib.evaluate import load_policy
from course_lib.lerobot_cli import check_train_arguments
from course_lib.smolvla.backbone import SHIPPED_BACKBONE, build_backbone, check_backbone, every_weight_from_the_checkpoint

FEATURES = training.CAMERA_FEATURES


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("smolvla") / "dataset", episodes_per_task=2, n_frames=32)


def smolvla(dataset_root: Path, output_dir: Path, **overrides) -> training.TrainConfig:
    settings = {"features": FEATURES, "device": "cpu", "min_val_frames": 10, **overrides}
    return training.preset("smoke", "smolvla", dataset_root, output_dir, **settings)


@pytest.fixture(scope="module")
def base_model(dataset_root, tmp_path_factory) -> Path:
    """A SmolVLA trained a few steps on the shipped backbone's VLM-stage weights (``load_vlm_weights=True``, as the
    shipped base is made): the 'pretrained base' of the fine-tuning tests and of LeRobot's own commands below."""
    run = tmp_path_factory.mktemp("smolvla_base") / "run"
    training.train(smolvla(dataset_root, run, policy_options={"load_vlm_weights": True}))
    return run / "checkpoints" / "best" / "pretrained_model"


def test_the_shipped_backbone_is_what_build_backbone_writes(tmp_path):
    built = build_backbone(tmp_path / "backbone")
    for name in ("config.json", "tokenizer.json", "course_backbone.json"):
        assert (built / name).read_text() == (SHIPPED_BACKBONE / name).read_text(), name
    from transformers import AutoProcessor, AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(built)  # what LeRobot's pre-processor loads
    processor = AutoProcessor.from_pretrained(built)  # what SmolVLA's model loads
    assert processor.tokenizer.fake_image_token_id == tokenizer.convert_tokens_to_ids("<fake_token_around_image>")
    assert tokenizer.global_image_token_id == tokenizer.convert_tokens_to_ids("<global-img>")


def test_a_missing_backbone_folder_names_the_rebuild_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="course_lib.smolvla.backbone"):
        check_backbone(tmp_path / "nowhere")
    partial = shutil.copytree(SHIPPED_BACKBONE, tmp_path / "partial")
    (partial / "tokenizer.json").unlink()
    with pytest.raises(FileNotFoundError, match="lacks tokenizer.json"):
        check_backbone(partial)
    options = {"vlm_model_name": str(tmp_path / "nowhere")}
    with pytest.raises(FileNotFoundError, match="smolvla.backbone"):
        training.Run(smolvla(Path("unused"), tmp_path / "run", policy_options=options))


def test_lora_trains_only_the_adapters_and_saves_them_alone(dataset_root, base_model, tmp_path):
    config = smolvla(dataset_root, tmp_path / "lora", pretrained_path=base_model, peft={"r": 4, "lora_alpha": 4})
    run = training.Run(config)
    trainable = sum(p.numel() for p in run.policy.parameters() if p.requires_grad)
    total = sum(p.numel() for p in run.policy.parameters())
    assert 0 < trainable < total / 10
    run.close()
    result = training.train(config)
    saved = result.best_checkpoint / "pretrained_model"
    assert (saved / "adapter_model.safetensors").is_file() and not (saved / "model.safetensors").exists()
    assert json.loads((saved / "config.json").read_text())["use_peft"] is True


def test_a_killed_lora_run_resumes_with_its_adapters(dataset_root, base_model, tmp_path):
    config = smolvla(dataset_root, tmp_path / "lora", pretrained_path=base_model, peft={"r": 4})
    first = training.train(training.replace(config, max_steps_this_run=2))
    assert first.stop_reason == "paused" and first.final_step == 2
    second = training.train(config)
    assert second.final_step == config.steps and second.stop_reason in ("finished", "early_stopping")


def test_a_lora_checkpoint_loads_merged_and_acts_as_the_unmerged_adapter(dataset_root, base_model, tmp_path):
    from lerobot.policies.smolvla import SmolVLAPolicy
    from peft import PeftModel

    result = training.train(smolvla(dataset_root, tmp_path / "lora", pretrained_path=base_model, peft={"r": 4}))
    adapter_dir = result.best_checkpoint / "pretrained_model"
    merged, preprocessor, postprocessor = load_policy(adapter_dir)
    assert not isinstance(merged, PeftModel) and isinstance(merged, SmolVLAPolicy)
    base_config = training.saved_policy_config(base_model)
    every_weight_from_the_checkpoint(base_config)  # as load_policy builds it on a CPU
    unmerged = PeftModel.from_pretrained(SmolVLAPolicy.from_pretrained(base_model, config=base_config),
                                         str(adapter_dir)).eval()
    batch = preprocessor(observation_batch(["pick the red cube and place it in the bin"]))
    assert torch.allclose(chunk(merged, batch), chunk(unmerged.base_model.model, batch), atol=1e-5)


def observation_batch(tasks: list[str]) -> dict:
    generator = torch.Generator().manual_seed(0)
    frame = torch.rand(1, 3, 96, 128, generator=generator)
    state = torch.rand(1, 6, generator=generator) * 40 - 20
    return {"observation.state": state.repeat(len(tasks), 1), "observation.images.front": frame.repeat(len(tasks), 1, 1, 1),
            "task": tasks}


def chunk(policy, batch: dict) -> torch.Tensor:
    """The policy's action chunk for ``batch``, with the flow-matching noise drawn from a fixed seed."""
    torch.manual_seed(0)
    with torch.inference_mode():
        return policy.predict_action_chunk(batch)


def test_the_instruction_reaches_the_model(base_model):
    """Same frame, same joints, same noise: only the words differ, and so do the actions."""
    policy, preprocessor, _ = load_policy(base_model)
    red, blue = "pick the red cube and place it in the bin", "pick the blue cube and place it in the bin"
    first, again, other = (chunk(policy, preprocessor(observation_batch([task]))) for task in (red, red, blue))
    assert torch.equal(first, again)  # deterministic for the same words
    assert (first - other).abs().max() > 1e-4


def test_peft_without_a_pretrained_policy_is_refused(dataset_root, tmp_path):
    with pytest.raises(ValueError, match="pretrained_path"):
        smolvla(dataset_root, tmp_path / "run", peft={"r": 4})
    with pytest.raises(ValueError, match="--policy.path"):
        check_train_arguments(["lerobot-train", "--policy.type=smolvla", "--peft.r=8"])
    with pytest.raises(FileNotFoundError, match="smolvla.backbone"):
        check_train_arguments(["lerobot-train", "--policy.type=smolvla", f"--policy.vlm_model_name={tmp_path}/none"])
    check_train_arguments(["lerobot-train", "--policy.path=lerobot/smolvla_base", "--peft.r=8"])  # fine


def test_a_misspelt_peft_option_names_the_close_match(dataset_root, base_model, tmp_path):
    config = smolvla(dataset_root, tmp_path / "run", pretrained_path=base_model, peft={"lora_alfa": 4})
    with pytest.raises(ValueError, match="lora_alpha"):
        training.Run(config)


def test_a_base_whose_features_the_dataset_lacks_is_refused(dataset_root, base_model, tmp_path):
    """The upstream stumble: lerobot/smolvla_base reads observation.images.camera1, a course dataset has .front."""
    renamed = shutil.copytree(base_model, tmp_path / "base")
    config_file = renamed / "config.json"
    saved = json.loads(config_file.read_text())
    saved["input_features"]["observation.images.camera1"] = saved["input_features"].pop("observation.images.front")
    config_file.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="observation.images.camera1 is not in the dataset.*rename_map"):
        training.Run(smolvla(dataset_root, tmp_path / "run", pretrained_path=renamed, peft={"r": 4}))


def test_lerobot_train_with_peft_then_lerobot_eval_on_the_simulated_arm(dataset_root, base_model, tmp_path):
    """LeRobot's own commands, as a learner types them, on the course's base: adapters out, an evaluation report."""
    environment = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    train = [str(Path(sys.executable).with_name("lerobot-train")), f"--policy.path={base_model}",
             "--dataset.repo_id=course/synthetic", f"--dataset.root={dataset_root}", "--steps=2", "--batch_size=2",
             "--num_workers=0", "--policy.device=cpu", "--policy.push_to_hub=false", "--save_freq=2",
             f"--output_dir={tmp_path / 'train'}", "--peft.method_type=LORA", "--peft.r=4"]
    done = subprocess.run(train, capture_output=True, text=True, env=environment, timeout=600)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    adapter = tmp_path / "train/checkpoints/last/pretrained_model"
    assert (adapter / "adapter_model.safetensors").is_file()
    evaluate = [str(Path(sys.executable).with_name("lerobot-eval")), f"--policy.path={adapter}", "--policy.device=cpu",
                "--env.type=so100_sim", "--env.observation_height=96", "--env.observation_width=128",
                "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}"]
    done = subprocess.run(evaluate, capture_output=True, text=True, env=environment, timeout=600)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    assert (tmp_path / "eval/eval_info.json").is_file()


def test_a_shipped_base_installs_as_an_ordinary_checkpoint(base_model, tmp_path, monkeypatch):
    """The shipped copy names its backbone by a placeholder; the installed one by this checkout's path."""
    from course_lib.config import load_config
    from course_lib.smolvla import study

    shipped = shutil.copytree(base_model, tmp_path / "shipped")
    study.replace_in_json_files(shipped, str(SHIPPED_BACKBONE), study.BACKBONE_PLACEHOLDER)
    assert str(SHIPPED_BACKBONE) not in (shipped / "config.json").read_text()
    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path / "workspace"))
    installed = study.install_base(load_config(), source=shipped)
    assert str(SHIPPED_BACKBONE) in (installed / "config.json").read_text()
    policy, _, _ = load_policy(installed)
    assert policy.config.vlm_model_name == str(SHIPPED_BACKBONE)


def test_an_installed_base_names_the_backbone_where_the_checkout_is_now(base_model, tmp_path, monkeypatch):
    """After `mv` of the checkout, installing again points the workspace copy at the moved backbone."""
    from course_lib.config import load_config
    from course_lib.smolvla import study

    shipped = shutil.copytree(base_model, tmp_path / "shipped")
    study.replace_in_json_files(shipped, str(SHIPPED_BACKBONE), study.BACKBONE_PLACEHOLDER)
    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path / "workspace"))
    installed = study.install_base(load_config(), source=shipped)
    study.replace_in_json_files(installed, str(SHIPPED_BACKBONE), "/old/path/data/smolvlm_tiny")  # the old place
    study.install_base(load_config(), source=shipped)
    for name in ("config.json", "policy_preprocessor.json"):
        assert "/old/path" not in (installed / name).read_text() and str(SHIPPED_BACKBONE) in (installed / name).read_text()


@pytest.mark.parametrize("recorded", ["<course data>/smolvlm_tiny", "/old/path/data/smolvlm_tiny"])
def test_a_smolvla_folder_loads_with_the_placeholder_or_a_moved_backbone(base_model, tmp_path, recorded):
    from course_lib.smolvla import study

    folder = shutil.copytree(base_model, tmp_path / "base")
    study.replace_in_json_files(folder, str(SHIPPED_BACKBONE), recorded)
    policy, preprocessor, _ = load_policy(folder)
    assert policy.config.vlm_model_name == str(SHIPPED_BACKBONE)
    assert preprocessor(observation_batch(["pick the red cube and place it in the bin"]))  # the tokenizer loaded


def test_a_lora_checkpoint_whose_base_moved_loads_with_base_dir(dataset_root, base_model, tmp_path):
    base = shutil.copytree(base_model, tmp_path / "base")
    result = training.train(smolvla(dataset_root, tmp_path / "lora", pretrained_path=base, peft={"r": 4}))
    moved = base.rename(tmp_path / "moved_base")
    adapter_dir = result.best_checkpoint / "pretrained_model"
    with pytest.raises(FileNotFoundError, match="--base-dir"):
        load_policy(adapter_dir)
    policy, _, _ = load_policy(adapter_dir, base_dir=moved)
    assert policy.config.vlm_model_name == str(SHIPPED_BACKBONE)


def test_the_shipped_smolvla_base_runs_a_suite_from_the_command_line(capsys):
    from course_lib.evaluate.command import main
    from course_lib.smolvla.study import SHIPPED_BASE

    assert main(["--policy", str(SHIPPED_BASE), "--suite", "spatial", "--episodes", "1", "--episode-length", "2"]) == 0
    assert "episodes=1" in capsys.readouterr().out


def test_the_study_runs_are_lora_full_and_scratch_with_their_lerobot_commands(monkeypatch, tmp_path):
    from course_lib.config import load_config
    from course_lib.smolvla import study

    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path))
    course = load_config()
    lora, full, scratch = (study.finetune_config(course, 2, regime) for regime in study.REGIMES)
    assert lora.peft and lora.pretrained_path == full.pretrained_path == study.base_model_dir(course)
    assert full.peft is None and scratch.pretrained_path is None and scratch.peft is None
    command = study.lerobot_train_command(lora)
    assert f"--policy.path={study.base_model_dir(course)}" in command and "--peft.r=16" in command
    assert "--policy.type=smolvla" in study.lerobot_train_command(study.pretrain_config(course))
    assert study.parse_run("full_n25") == ("full", 25)
    with pytest.raises(ValueError, match="lora_n25"):
        study.parse_run("lora25")
    with pytest.raises(ValueError, match="regimes"):
        study.finetune_config(course, 2, "qlora")


def test_the_study_pretrains_on_the_vlm_stage_weights_and_compares_a_frozen_vision_encoder(monkeypatch, tmp_path):
    from course_lib.config import load_config
    from course_lib.smolvla import study

    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path))
    course = load_config()
    assert study.backbone_options(backbone=build_backbone(tmp_path / "config_only")) == {}  # random weights
    options = study.backbone_options()  # the shipped backbone holds the VLM stage's weights
    assert options["load_vlm_weights"] is True and options["freeze_vision_encoder"] is study.FREEZE_VISION
    chosen, other = study.pretrain_config(course), study.pretrain_config(course, freeze_vision=not study.FREEZE_VISION)
    assert chosen.policy_options["freeze_vision_encoder"] != other.policy_options["freeze_vision_encoder"]
    assert chosen.output_dir != other.output_dir and "--policy.load_vlm_weights=true" in study.lerobot_train_command(chosen)
    assert study.OTHER_VISION_CONDITION not in study.conditions(course)  # listed once that run exists
    other.output_dir.mkdir(parents=True)
    assert study.conditions(course)[study.OTHER_VISION_CONDITION][0] == other.output_dir


def test_the_comparison_tables_show_each_result_with_its_interval_or_not_run():
    from course_lib.smolvla.tables import comparison_table, grounding_table

    one = {"successes": 3, "n": 100, "ci_low": 0.01, "ci_high": 0.085, "wrong_cube": 2}
    saved = {"smolvla": {"smolvla_lora_n25": one, "grounding_smolvla_lora_n25_other": one}, "vla": {"act_n10": one}}
    table = comparison_table(saved, (10, 25))
    assert "| SmolVLA base + LoRA | not run | 3/100 (1%–8%), 2 wrong cube |" in table
    assert "| ACT (camera + joints) | 3/100 (1%–8%), 2 wrong cube | not run |" in table
    assert "| SmolVLA base + LoRA | not run | 3/100 (1%–8%), 2 wrong cube |" in grounding_table(saved, (10, 25))


def test_the_tables_put_step_12s_latest_rows_beside_smolvla_at_workshop_scale(monkeypatch, tmp_path):
    from course_lib.config import load_config
    from course_lib.smolvla import study
    from course_lib.smolvla.tables import comparison_table

    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path))
    monkeypatch.setenv("COURSE_SCALE", "workshop")
    table = comparison_table(study.saved_results(load_config()), (25,))
    assert "| ACT (camera + joints) | 34/100 (25%–44%), 1 wrong cube |" in table  # data/vla_study's episodes
    assert "| OpenVLA recipe, OFT head: base + LoRA | 6/100 (3%–12%), 1 wrong cube |" in table
    assert "SmolVLA base + LoRA" not in table  # nothing measured in this workspace yet: no empty row


def test_results_saved_side_by_side_by_two_evaluations_all_stay(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from course_lib.smolvla.study import save_result

    path = tmp_path / "results" / "smolvla_study_smoke.json"
    names = [f"condition_{i}" for i in range(40)]
    with ThreadPoolExecutor(max_workers=2) as pool:  # as two terminals would, each adding its own rows
        list(pool.map(lambda name: save_result(path, name, {"successes": int(name[-1])}), names))
    assert sorted(json.loads(path.read_text())) == sorted(names)


def test_the_failure_table_counts_each_mode_of_each_condition():
    from course_lib.smolvla.tables import failure_table

    failures = {"wrong_cube": 1, "never_reached": 70, "closed_too_early": 28, "edge_grasp": 0, "dropped": 1,
                "timeout": 0, "safety_stop": 0}
    table = failure_table({"smolvla_scratch_n25": {"successes": 0, "n": 100, "failures": failures},
                           "older_result": {"successes": 3, "n": 100}})  # saved before failure modes: left out
    assert "| smolvla_scratch_n25 | 0/100 | 1 | 70 | 28 | 0 | 1 | 0 |" in table
    assert "older_result" not in table and "safety_stop" not in table
