"""``python -m course_lib.vla.lerobot_policy.export <run>``: make a VLA run loadable with ``--policy.path=<run>``.

It writes LeRobot's ``config.json`` (``type: course_vla``) and the two processor files into the run
folder, beside ``best/``, and prints the commands that use it. Nothing is copied: the config points at
``best/`` by a relative path, so the run keeps working when it moves, and a run trained further after
the export is loaded as it is then. ``--output DIR`` writes the folder elsewhere (needed for a model
folder that is not a run, e.g. a ``best/`` or the shipped base).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from course_lib import cli

N_JOINTS = 6


def export_lerobot_folder(run: Path, output: Path | None = None) -> Path:
    """Write the LeRobot policy folder for ``run`` (default: the run folder itself) and return it."""
    from course_lib.vla.lerobot_policy.configuration_course_vla import (
        EXPORT_COMMAND, LEROBOT_CONFIG, RUN_FILE, CourseVLAConfig)
    from course_lib.vla.lerobot_policy.processor_course_vla import make_course_vla_pre_post_processors

    run = Path(run)
    model = run / "best" if (run / "best").is_dir() else run
    if not (model / RUN_FILE).is_file():
        raise FileNotFoundError(f"{run} is not a course VLA run (no {RUN_FILE} in it or in its best/): train one "
                                "with `python -m course_lib.vla.train ...` first, then export that run")
    if output is None and model == run:
        raise ValueError(f"{run} is a model folder, not a run (its {LEROBOT_CONFIG} is transformers'): pass its run "
                         f"folder, or `{EXPORT_COMMAND} {run} --output <new folder>`")
    output = Path(output or run)
    if (output / RUN_FILE).is_file():
        raise ValueError(f"{output} holds a VLA model, whose {LEROBOT_CONFIG} the export would overwrite: pass "
                         "--output a folder of its own")
    output.mkdir(parents=True, exist_ok=True)
    config = CourseVLAConfig(vla_model=os.path.relpath(model.resolve(), output.resolve()), device=_device(),
                             input_features=input_features(json.loads((model / RUN_FILE).read_text())),
                             output_features={"action": _feature("ACTION", (N_JOINTS,))})
    config.save_pretrained(output)
    for pipeline in make_course_vla_pre_post_processors(config):
        pipeline.save_pretrained(output)
    return output


def input_features(info: dict) -> dict:
    """The joint state and the run's camera at the course's frame size (the VLA resizes any size itself)."""
    from course_lib.rollout import DEFAULT_IMAGE_SIZE

    height, width = DEFAULT_IMAGE_SIZE
    return {"observation.state": _feature("STATE", (N_JOINTS,)),
            f"observation.images.{info.get('camera', 'front')}": _feature("VISUAL", (3, height, width))}


def _device() -> str:
    """Where the policy runs unless ``--policy.device`` says otherwise (stated, so LeRobot need not warn)."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _feature(kind: str, shape: tuple[int, ...]):
    from lerobot.configs import FeatureType, PolicyFeature

    return PolicyFeature(type=FeatureType[kind], shape=shape)


def usage(folder: Path) -> str:
    """The commands that run the exported policy: LeRobot's evaluation and rollout, and the course's server.

    ``lerobot-eval`` writes its report and videos under the workspace: its default, ``./outputs/eval``,
    would land in the learner's checkout.
    """
    from course_lib.config import load_config

    eval_dir = load_config().workspace / "eval" / Path(folder).resolve().name
    features = json.loads((folder / "config.json").read_text())["input_features"]
    camera_key = next(key for key in features if key.startswith("observation.images."))
    _, height, width = features[camera_key]["shape"]
    camera = camera_key.removeprefix("observation.images.")
    return "\n".join([
        f"Wrote a LeRobot policy (type course_vla) into {folder}. Run it with:",
        f"  lerobot-eval --policy.path={folder} --env.type=so100_sim --env.cameras='[{camera}]' "
        f"--env.observation_height={height} --env.observation_width={width} --eval.n_episodes=10 --eval.batch_size=1 "
        f"--output_dir={eval_dir}",
        f"  lerobot-rollout --strategy.type=base --policy.path={folder} --robot.type=so100_sim "
        f"--robot.cameras='{{{camera}: {{type: so100_sim_camera, width: {width}, height: {height}}}}}' "
        "--task='pick the red cube and place it in the bin' --duration=20 --display_data=false --play_sounds=false",
        f"  python -m course_lib.deploy.server --kind vla --policy {folder} --socket \"$XDG_RUNTIME_DIR/policy.sock\"",
    ])


def _main(argv: list[str]) -> int:
    parser = cli.parser("Make a course VLA run loadable by LeRobot's CLIs (--policy.path).",
                        prog="python -m course_lib.vla.lerobot_policy.export")
    parser.add_argument("run", type=Path, help="the run folder of python -m course_lib.vla.train (holding best/)")
    parser.add_argument("--output", type=Path, help="write the LeRobot folder here instead of into the run")
    args = parser.parse_args(argv)
    print(usage(export_lerobot_folder(args.run, args.output)))
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
