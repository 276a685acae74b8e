"""Check that this machine can run the course, and say how to fix what it cannot.

Run ``python -m course_lib.doctor`` (or the first cells of ``notebooks/00_setup.ipynb``). Each
check prints one line: ``✓`` passed, ``!`` a warning worth reading, ``✗`` a failure with its fix.
The command exits with status 1 when a *required* check fails, so scripts can stop early.
"""

from __future__ import annotations

import importlib.metadata
import platform
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from packaging.requirements import Requirement

from course_lib import cli
from course_lib.config import CourseConfig, load_config

DISTRIBUTION = "so100-course"
KEY_PACKAGES = ("torch", "lerobot", "mujoco", "transformers", "peft")
# The CUDA 12.8 wheel index of PyTorch; a learner with a GPU reinstalls the pinned torch from it.
TORCH_CUDA_INDEX = "https://download.pytorch.org/whl/cu128"


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    detail: str
    fix: str = ""
    required: bool = True

    @property
    def symbol(self) -> str:
        return "✓" if self.ok else ("✗" if self.required else "!")

    def line(self) -> str:
        text = f"{self.symbol} {self.name}: {self.detail}"
        return f"{text}\n    fix: {self.fix}" if self.fix and not self.ok else text


def check_python() -> CheckResult:
    version = platform.python_version()
    ok = sys.version_info[:2] == (3, 12)
    return CheckResult(
        "Python", ok, f"{version} (the course needs 3.12)",
        fix="create the environment with `make setup` (it finds Python 3.12 via pyenv or PYTHON=...)",
    )


def pinned_requirements() -> dict[str, Requirement]:
    """The pins of this package as installed, read from its metadata (pyproject.toml is the source)."""
    requirements = [Requirement(text) for text in importlib.metadata.requires(DISTRIBUTION) or []]
    return {req.name.lower(): req for req in requirements if req.marker is None}


def installed_version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def check_package(requirement: Requirement) -> CheckResult:
    version = installed_version(requirement.name)
    ok = version is not None and requirement.specifier.contains(version, prereleases=True)
    return CheckResult(
        requirement.name, ok, f"{version or 'not installed'} (pinned {requirement.specifier})",
        fix="reinstall the pinned environment: rm -rf .venv && make setup",
    )


def check_other_pins(pins: dict[str, Requirement]) -> CheckResult:
    others = [req for name, req in pins.items() if name not in KEY_PACKAGES]
    wrong = [f"{req.name} {installed_version(req.name) or 'missing'}" for req in others
             if not check_package(req).ok]
    detail = f"{len(others) - len(wrong)}/{len(others)} other pinned packages match"
    return CheckResult(
        "Other packages", not wrong, detail + (f"; wrong: {', '.join(wrong)}" if wrong else ""),
        fix="reinstall the pinned environment: rm -rf .venv && make setup",
    )


def nvidia_gpu_names() -> list[str]:
    """GPUs the driver sees, independent of torch: the ground truth for the CPU-torch trap."""
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        listing = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [line.split(":", 1)[1].split("(")[0].strip() for line in listing.stdout.splitlines()
            if line.startswith("GPU")]


def check_cuda() -> CheckResult:
    """Report the accelerator and catch LeRobot's install replacing a CUDA torch by a CPU one."""
    import torch

    gpus = nvidia_gpu_names()
    if torch.cuda.is_available():
        return CheckResult("CUDA", True, f"{torch.cuda.get_device_name(0)} (torch built for CUDA {torch.version.cuda})")
    if not gpus:
        return CheckResult("CUDA", True, "no NVIDIA GPU here: smoke and workshop scales run on the CPU")
    build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}, which this driver cannot run"
    return CheckResult(
        "CUDA", False, f"{gpus[0]} is installed but torch {torch.__version__} is {build}",
        fix=(f"installing LeRobot can swap in a CPU torch; reinstall the GPU build: pip install --force-reinstall "
             f"torch=={torch.__version__.split('+')[0]} --index-url {TORCH_CUDA_INDEX}"),
    )


def check_renderer() -> CheckResult:
    """MuJoCo must render off-screen: every camera image in the course depends on it."""
    import os

    backend = os.environ.get("MUJOCO_GL", "egl")
    try:
        from course_lib.sim.rendering import check_renderer as render_probe

        render_probe()
    except Exception as error:  # any failure here means "no images": report it, never crash the doctor
        return CheckResult("Headless rendering", False, f"MUJOCO_GL={backend} failed: {error}",
                           fix=renderer_fix(backend))
    return CheckResult("Headless rendering", True, f"MuJoCo renders off-screen with MUJOCO_GL={backend}")


def renderer_fix(backend: str) -> str:
    packages = {"egl": "libegl1 libgl1-mesa-dri libopengl0", "osmesa": "libosmesa6"}.get(backend)
    if packages is None:
        return "set MUJOCO_GL=egl (or osmesa) before starting Python"
    return f"sudo apt-get install -y {packages}, or try the other backend: export MUJOCO_GL={'osmesa' if backend == 'egl' else 'egl'}"


def check_ffmpeg() -> CheckResult:
    path = shutil.which("ffmpeg")
    return CheckResult(
        "FFmpeg", path is not None, path or "not found (video decoding falls back to a slower path, with noisy errors)",
        fix="sudo apt-get install -y ffmpeg (conda: conda install -c conda-forge ffmpeg; macOS: brew install ffmpeg)",
    )


def existing_parent(path: Path) -> Path:
    while not path.exists():
        path = path.parent
    return path


def check_disk(config: CourseConfig) -> CheckResult:
    free_gb = shutil.disk_usage(existing_parent(config.workspace)).free / 1e9
    needed = config.sizes.min_free_disk_gb
    return CheckResult(
        "Disk space", free_gb >= needed, f"{free_gb:.0f} GB free at {config.workspace} ({needed:g} GB needed at {config.scale} scale)",
        fix="free some space, or point COURSE_WORKSPACE at a larger disk",
    )


def check_workspace(config: CourseConfig) -> CheckResult:
    try:
        config.ensure_workspace()
    except PermissionError as error:
        return CheckResult("Workspace", False, str(error), fix="export COURSE_WORKSPACE=/a/writable/folder")
    return CheckResult("Workspace", True, f"{config.workspace} is writable")


def hub_reachable(timeout_s: float = 3.0) -> bool:
    try:
        socket.create_connection(("huggingface.co", 443), timeout=timeout_s).close()
    except OSError:
        return False
    return True


def check_hub(config: CourseConfig) -> CheckResult:
    if config.hub_offline:
        return CheckResult("Model hub", True, "offline mode (HF_HUB_OFFLINE=1): the course uses only local models and data",
                           required=False)
    if hub_reachable():
        return CheckResult("Model hub", True, "huggingface.co is reachable; hub ids in the notebooks will download",
                           required=False)
    return CheckResult("Model hub", False, "huggingface.co is unreachable and offline mode is off",
                       fix="export HF_HUB_OFFLINE=1 (otherwise every model or dataset lookup waits on retries)",
                       required=False)


def check_arms(config: CourseConfig) -> list[CheckResult]:
    """On hardware (``COURSE_HARDWARE=1``): do the follower's and the leader's six motors answer?"""
    from course_lib.hardware import check_arm

    arms = {"follower": config.robot_port, "leader": config.leader_port}
    results = []
    for role, port in arms.items():
        if port is None:
            results.append(CheckResult(f"{role} arm", False, "no port set", required=False,
                                       fix=f"set COURSE_{'ROBOT' if role == 'follower' else 'LEADER'}_PORT "
                                           "(find it with `lerobot-find-port`)"))
            continue
        ok, detail = check_arm(port, role)
        results.append(CheckResult(f"{role} arm", ok, detail, fix="see the message; then run this check again"))
    return results


def run_checks(config: CourseConfig | None = None) -> list[CheckResult]:
    config = config or load_config()
    pins = pinned_requirements()
    checks: list[Callable[[], CheckResult]] = [
        check_python,
        *[(lambda req=pins[name]: check_package(req)) for name in KEY_PACKAGES if name in pins],
        lambda: check_other_pins(pins),
        check_cuda,
        check_renderer,
        check_ffmpeg,
        lambda: check_workspace(config),
        lambda: check_disk(config),
        lambda: check_hub(config),
    ]
    return [check() for check in checks] + (check_arms(config) if config.hardware else [])


def report(results: list[CheckResult]) -> bool:
    """Print one line per check; return True when every required check passed."""
    for result in results:
        print(result.line())
    failed = [r.name for r in results if r.required and not r.ok]
    print(f"\n{'All required checks passed.' if not failed else 'Required checks failed: ' + ', '.join(failed)}")
    return not failed


def _main(argv: list[str]) -> int:
    cli.parser("Check that this machine can run the course; exit 1 when a required check fails.",
               prog="python -m course_lib.doctor").parse_args(argv)
    return 0 if report(run_checks()) else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m course_lib.doctor``; a bad setting (e.g. ``COURSE_SCALE``) prints one line, exit 2."""
    return cli.run(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
