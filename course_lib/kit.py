"""A workshop kit: the long work of the notebooks done once, then installed on every laptop in minutes.

At workshop scale the notebooks record and train for about an hour on a 2-core laptop, but each first looks in
``workspace/`` and reuses what it finds: a teacher does that work once (``make workshop-kit``) into one archive,
each student installs it (``make workshop-kit-install KIT=...``), and the notebooks start at once. :func:`artefacts`
lists what they reuse, made with the course's own calls only (a notebook resumes a run only if made with its very
settings). Left out: what notebooks make again on every run (01's calibrations, 02's demos and camera frames, 03's
exports, 05's and 06's logs) and ``checkpoints/frame_cache`` (keyed by absolute paths, remade on first use).

The archive is a plain ``.tar``: mp4 video does not compress, and gzip took a smoke kit's weights and optimizer
state from 398 to 338 MiB only, while its install then took 7 s instead of 2 (a ``.tar.gz`` installs too). The
install trusts nothing in it: every member path is checked before a byte is written (no absolute path, no ``..``,
links only inside their artefact), every file's sha256 is compared with the manifest, and all of it lands in a
folder inside the workspace, moved into place only when everything checked out. Saved runs name absolute paths
(their dataset, their base, the backbone in ``data/``); a plain copy at another path makes the VLA and SmolVLA
runs refuse to resume ("a different config"), so the install points those paths in ``.json`` files at this machine.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import posixpath
import re
import shutil
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path, PurePosixPath
from typing import Any

from course_lib import cli
from course_lib.config import DATA_DIR, SCALES, CourseConfig, check_writable, load_config

MANIFEST = "kit_manifest.json"
KIT_FORMAT = 1
CHECKOUT = DATA_DIR.parent  # whose data/ the saved runs name (the course is installed editable)
VERSIONED_PACKAGES = ("torch", "lerobot", "transformers", "mujoco")
FINISHED = ("finished", "early_stopping")  # with any other stop reason the students' notebooks would train on
SHIPPED_BASES = {"data/vla_base": "config.json", "data/smolvla_base": "model.safetensors"}
"""What 04b fine-tunes (its ``ensure_base`` calls); without them it pretrains new bases, which no kit packs."""


class KitError(ValueError):
    """A kit that cannot be built or installed as asked; the message names the problem and the fix."""


# ── What the notebooks reuse ────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class Artefact:
    """One workspace folder that notebooks reuse instead of making it again."""

    name: str
    notebooks: tuple[str, ...]
    path: Path  # absolute, inside config.workspace
    builder: str  # the course call that makes it, completes it, or returns at once when it is done
    build: Callable[[bool], Any]  # runs it (progress bars or not): the folder it made, or a run made there


def artefacts(config: CourseConfig) -> list[Artefact]:
    """What the notebooks reuse at ``config.scale``, in the order it is made (later artefacts use earlier ones)."""
    from course_lib import train as training
    from course_lib.record import course_record_config, ensure_demonstrations, ensure_recorded
    from course_lib.smolvla import study as smolvla
    from course_lib.vla import study as vla
    from course_lib.vla.datasets import finetuning_config

    demos, red = max(vla.STUDY_SIZES[config.scale].demos), course_record_config(config, ("red",)).root
    smolvla_base = config.checkpoints_dir / "smolvla_base_shipped"  # where smolvla.study.ensure_base copies it

    def act(name: str, notebooks: tuple[str, ...], features: str = "CAMERA_FEATURES", **options: Any) -> Artefact:
        folder = config.checkpoints_dir / f"{name}_{config.scale}"
        run = training.preset(config.scale, "act", red, folder, features=getattr(training, features),
                              seed=config.seed, **options)
        call = f'train(preset(scale, "act", red, {folder.name}, features={features}, seed=seed'
        return Artefact(name, notebooks, folder, call + "".join(f", {k}={v}" for k, v in options.items()) + "))",
                        lambda progress: training.train(run))

    def smolvla_run(regime: str) -> Artefact:
        run = smolvla.finetune_config(config, demos, regime, base=smolvla_base / "pretrained_model")
        return Artefact(f"smolvla_{regime}", ("04b",), run.output_dir, f'train_run(finetune_config(config, {demos}, '
                        f'"{regime}", base=smolvla.ensure_base(config)))', lambda progress: smolvla.train_run(run))

    return [
        Artefact("pick_place_dataset", ("02", "03"), course_record_config(config).root,
                 "ensure_demonstrations(config)", lambda progress: ensure_demonstrations(config, progress=progress)[0]),
        Artefact("pick_red_dataset", ("04", "05"), red, 'ensure_demonstrations(config, colors=("red",))',
                 lambda progress: ensure_demonstrations(config, colors=("red",), progress=progress)[0]),
        act("act_camera", ("04", "05", "06")),  # 05 and 06 call ensure_policy(config): the same run
        act("act_privileged", ("04",), "PRIVILEGED_FEATURES", batch_size=2 * config.sizes.train["act"].batch_size),
        act("act_camera_untrained", ("05",), steps=1, eval_every=1, lr=1e-12),
        Artefact("vla_green_demos", ("04b",), finetuning_config(config, demos).root,
                 f"ensure_recorded(finetuning_config(config, {demos}))",
                 lambda progress: ensure_recorded(finetuning_config(config, demos), progress)[0]),
        Artefact("vla_lora", ("04b",), vla.run_dir(config, f"vla_lora_base-{vla.base_tag(vla.SHIPPED_BASE)}_n{demos}"),
                 f'vla.study.finetune(config, {demos}, "lora", base_dir=vla.study.ensure_base(config))',
                 lambda progress: vla.finetune(config, demos, "lora", progress, base_dir=vla.ensure_base(config))),
        Artefact("smolvla_base", ("04b",), smolvla_base, "smolvla.study.ensure_base(config)",
                 lambda progress: smolvla.ensure_base(config).parent),
        smolvla_run("lora"),
        smolvla_run("full"),
    ]


def build_kit(output: Path, scale: str = "workshop", progress: bool = True) -> Path:
    """Make what is missing of :func:`artefacts` at ``scale`` (reuse the rest), then pack it all into ``output``."""
    start, output = time.perf_counter(), Path(output)
    config = replace(load_config(), scale=scale)
    config.ensure_workspace()
    for folder, marker in SHIPPED_BASES.items():
        if not (CHECKOUT / folder / marker).is_file():
            raise KitError(f"{CHECKOUT / folder} lacks {marker}: restore it (git checkout -- {folder}), build again")
    chosen = artefacts(config)
    entries = [_build_one(artefact, config, f"[{n}/{len(chosen)}]", progress) for n, artefact in enumerate(chosen, 1)]
    _pack(output, config, entries, progress)
    print(f"kit={output} size_mb={output.stat().st_size / 2**20:.1f} build_s={time.perf_counter() - start:.0f}")
    return output


def _build_one(artefact: Artefact, config: CourseConfig, label: str, progress: bool) -> dict[str, Any]:
    """Run the artefact's builder; a run that stopped unfinished, or landed elsewhere, is not packed."""
    relative = artefact.path.relative_to(config.workspace).as_posix()
    if progress:
        doing = "found, checking it" if artefact.path.exists() else "missing, making it"
        print(f"{label} {artefact.name} (notebook {', '.join(artefact.notebooks)}): {relative} {doing} with "
              f"{artefact.builder}", flush=True)
    built = artefact.build(progress)
    if getattr(built, "stop_reason", FINISHED[0]) not in FINISHED:
        raise KitError(f"{built.output_dir} stopped unfinished ({built.stop_reason}): build the kit again to resume it")
    if Path(getattr(built, "output_dir", built)).absolute() != artefact.path.absolute():
        raise RuntimeError(f"{artefact.name} was built in {built}, but course_lib/kit.py says {artefact.path}")
    return {"name": artefact.name, "notebooks": list(artefact.notebooks), "path": relative, "builder": artefact.builder}


def _pack(output: Path, config: CourseConfig, entries: list[dict[str, Any]], progress: bool) -> None:
    """Write the archive beside ``output``, then rename it: a killed build never leaves a kit that looks whole."""
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(output.name + ".partial")
    files: list[dict[str, Any]] = []
    links: list[dict[str, str]] = []  # a checkpoint's best/ and last/ point at its step folders
    try:
        with tarfile.open(partial, "w", format=tarfile.PAX_FORMAT) as tar:
            for entry in entries:
                size = _pack_artefact(tar, config.workspace, entry["path"], files, links)
                if progress:
                    print(f"packed {entry['path']}: {size / 2**20:.1f} MB", flush=True)
            manifest = {"kit_format": KIT_FORMAT, "course_version": course_version(), "scale": config.scale,
                        "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "versions": package_versions(),
                        "built_in": {"workspace": str(config.workspace.absolute()), "checkout": str(CHECKOUT)},
                        "artefacts": entries, "files": files, "links": links}
            data, info = json.dumps(manifest, indent=1).encode(), tarfile.TarInfo(MANIFEST)
            info.size, info.mtime = len(data), int(time.time())
            tar.addfile(info, io.BytesIO(data))  # last: it holds the checksums of everything packed before it
        os.replace(partial, output)
    finally:
        partial.unlink(missing_ok=True)


def _pack_artefact(tar: tarfile.TarFile, workspace: Path, artefact: str, files: list, links: list) -> int:
    """Add one artefact's files (with their sha256) and links (only those that stay inside it); its bytes."""
    size = 0
    for path in _walk(workspace / artefact):
        name = path.relative_to(workspace).as_posix()
        info = tar.gettarinfo(path, arcname=name)
        info.uid, info.gid, info.uname, info.gname = 0, 0, "", ""  # the teacher's user name stays home
        if info.issym():
            if not _link_stays_inside(name, info.linkname, artefact):
                raise KitError(f"{path} links to {info.linkname}, outside {artefact}: a kit holds no such link")
            tar.addfile(info)
            links.append({"path": name, "target": info.linkname})
            continue
        files.append({"path": name, "size": info.size, "sha256": _sha256(path)})
        size += info.size
        with open(path, "rb") as source:  # a file changed in between fails the install's check, never passes it
            tar.addfile(info, source)
    return size


def _walk(root: Path) -> Iterator[Path]:
    """Every file and link under ``root`` in a fixed order; a link is packed as a link, never followed."""
    for folder, dirs, names in os.walk(root):
        here = Path(folder)
        linked = [d for d in dirs if (here / d).is_symlink()]
        dirs[:] = sorted(d for d in dirs if d not in linked)
        for name in sorted(names + linked):
            if not ((here / name).is_symlink() or (here / name).is_file()):
                raise KitError(f"{here / name} is neither a file nor a link: move it out of the workspace")
            yield here / name


def course_version() -> str:
    """``git describe --always --dirty`` of the checkout, else (no git, or no repository) the package's version."""
    git = shutil.which("git") and subprocess.run(["git", "describe", "--always", "--dirty"], cwd=CHECKOUT,
                                                 capture_output=True, text=True)
    return git.stdout.strip() if git and git.returncode == 0 else metadata.version("so100-course")


def package_versions() -> dict[str, str]:
    installed = {found.metadata["Name"].lower(): found.version for found in metadata.distributions()}
    return {package: installed.get(package, "not installed") for package in VERSIONED_PACKAGES}


# ── Installing ──────────────────────────────────────────────────────────────────────────────


def install_kit(archive: Path, workspace: Path | None = None, scale: str | None = None,
                force: bool = False) -> list[Path]:
    """Check ``archive`` whole, then unpack it into ``workspace`` (default: the course's); return the artefacts."""
    archive, config = Path(archive), load_config()
    workspace, scale = Path(workspace or config.workspace).absolute(), scale or config.scale
    with _open_kit(archive) as tar:
        manifest = _manifest(tar, archive)
        if manifest["scale"] != scale:
            raise KitError(f"{archive} is a {manifest['scale']} kit but the course runs at {scale}: install a {scale} "
                           f"kit (make workshop-kit COURSE_SCALE={scale}) or set COURSE_SCALE={manifest['scale']}")
        members = _checked_members(tar, manifest, archive)
        check_writable(workspace)
        staging = Path(tempfile.mkdtemp(prefix=".kit-install-", dir=workspace))
        try:
            _extract(tar, members, manifest, staging, archive)
            _relocate(staging, manifest["built_in"], workspace)
            installed = _move_into_place(staging, manifest, workspace, force)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    if (here := course_version()) != manifest["course_version"]:
        print(f"note: kit of course version {manifest['course_version']}, checkout {here}: what changed trains again")
    return installed


def _open_kit(archive: Path) -> tarfile.TarFile:
    if not archive.is_file():
        raise FileNotFoundError(f"no kit at {archive}: copy the teacher's kit (make workshop-kit) here, pass its path")
    try:
        return tarfile.open(archive, "r:*")
    except tarfile.TarError:
        raise KitError(f"{archive} is not a workshop kit (not a tar archive): copy it again, or make one") from None


def _manifest(tar: tarfile.TarFile, archive: Path) -> dict[str, Any]:
    try:
        manifest = json.loads(tar.extractfile(tar.getmember(MANIFEST)).read())  # type: ignore[union-attr]
    except KeyError:
        raise KitError(f"{archive} holds no {MANIFEST}: not a workshop kit (make workshop-kit builds one)") from None
    except (tarfile.TarError, OSError, ValueError):
        raise KitError(f"{archive} is cut short or damaged (its manifest cannot be read): copy it again") from None
    if manifest.get("kit_format") != KIT_FORMAT:
        raise KitError(f"{archive} is kit format {manifest.get('kit_format')}, not {KIT_FORMAT}: build it again")
    return manifest


def _checked_members(tar: tarfile.TarFile, manifest: dict[str, Any], archive: Path) -> list[tarfile.TarInfo]:
    """Every member, checked against the manifest (paths, types, sizes) before a single byte is written."""
    homes = [_safe_name(entry["path"], archive) for entry in manifest["artefacts"]]
    files = {entry["path"]: entry["size"] for entry in manifest["files"]}
    links = {entry["path"]: entry["target"] for entry in manifest["links"]}
    members = [member for member in tar.getmembers() if member.name != MANIFEST]
    names = [_safe_name(member.name, archive) for member in members]
    if len(set(names)) != len(names) or any(a.startswith(b + "/") for a in homes for b in homes):
        raise KitError(f"{archive} holds a path twice: it was not built by make workshop-kit; build a new kit")
    for member in members:
        home = next((home for home in homes if member.name.startswith(home + "/")), None)
        if home is None or any(str(parent) in links for parent in PurePosixPath(member.name).parents):
            raise KitError(f"{archive}: {member.name} lies in no artefact of the manifest (or behind a link): refusing")
        if member.issym() and not (links.get(member.name) == member.linkname
                                   and _link_stays_inside(member.name, member.linkname, home)):
            raise KitError(f"{archive}: the link {member.name} -> {member.linkname} leaves its artefact: refusing")
        if not (member.issym() or member.isfile()):
            raise KitError(f"{archive}: {member.name} is neither a file nor a link: refusing")
        if member.isfile() and files.get(member.name) != member.size:
            raise KitError(f"{archive} is damaged: {member.name} has {member.size} bytes, the manifest says "
                           f"{files.get(member.name)}: copy the kit again")
    missing = sorted((set(files) | set(links)) - set(names))
    if missing:
        raise KitError(f"{archive} is incomplete ({len(missing)} files missing, e.g. {missing[0]}): copy it again")
    return members


def _safe_name(name: str, archive: Path) -> str:
    """``name`` when it is a plain relative path that stays inside the workspace; anything else is refused."""
    path = PurePosixPath(name)
    if not name or path.is_absolute() or "\\" in name or ".." in path.parts or path.as_posix() != name:
        raise KitError(f"{archive}: the member {name!r} would land outside the workspace (absolute path or '..'): "
                       "refusing to install it; use a kit that make workshop-kit built")
    return name


def _link_stays_inside(name: str, target: str, home: str) -> bool:
    """Whether the link ``name`` -> ``target`` (``name`` relative to the workspace) lands inside ``home``."""
    landing = posixpath.normpath(posixpath.join(posixpath.dirname(name), target))
    return bool(target) and not target.startswith("/") and "\\" not in target and landing.startswith(home + "/")


def _extract(tar: tarfile.TarFile, members: list[tarfile.TarInfo], manifest: dict[str, Any], staging: Path,
             archive: Path) -> None:
    """Write each file ourselves, hashing it (never ``tar.extract``); links last, so no file is written through one."""
    checksums = {entry["path"]: entry["sha256"] for entry in manifest["files"]}
    for member in (m for m in members if m.isfile()):
        target = staging / member.name
        target.parent.mkdir(parents=True, exist_ok=True)
        digest = hashlib.sha256()
        with tar.extractfile(member) as source, open(target, "xb") as sink:  # type: ignore[union-attr]
            for block in iter(lambda: source.read(1 << 20), b""):
                digest.update(block)
                sink.write(block)
        if digest.hexdigest() != checksums[member.name]:
            raise KitError(f"{archive} is damaged: {member.name} fails its sha256 (a corrupt copy): copy it again")
        os.utime(target, (member.mtime, member.mtime))
    for member in (m for m in members if m.issym()):
        (staging / member.name).parent.mkdir(parents=True, exist_ok=True)
        os.symlink(member.linkname, staging / member.name)


def _relocate(staging: Path, built_in: dict[str, str], workspace: Path) -> None:
    """Point the absolute paths that saved runs hold (the teacher's workspace and checkout) at this machine's."""
    moves = {built_in["workspace"]: str(workspace), built_in["checkout"]: str(CHECKOUT)}
    moves = {old: json.dumps(new)[1:-1] for old, new in moves.items() if old and old != new}  # as JSON holds it
    if not moves:
        return
    pattern = re.compile("(?:" + "|".join(map(re.escape, sorted(moves, key=len, reverse=True))) + r')(?=[/"])')
    for path in (path for path in staging.rglob("*.json") if path.is_file() and not path.is_symlink()):
        text = path.read_text(encoding="utf-8")
        if (moved := pattern.sub(lambda match: moves[match.group(0)], text)) != text:
            path.write_text(moved, encoding="utf-8")


def _move_into_place(staging: Path, manifest: dict[str, Any], workspace: Path, force: bool) -> list[Path]:
    """Compare every artefact with what the workspace holds first, then move them in: a refusal changes nothing.

    An artefact that holds the kit's files unchanged is left as it is, with what a notebook added (its logs)."""
    plan = []
    for entry in manifest["artefacts"]:
        new, target = staging / entry["path"], workspace / entry["path"]
        same = target.is_dir() and _tree(new).items() <= _tree(target).items()
        if (target.exists() or target.is_symlink()) and not same and not force:
            raise KitError(f"{target} already exists and differs from the kit's copy: move it away, or install with "
                           "--force (make workshop-kit-install KIT=... FORCE=1) to replace it")
        plan.append((new, target, same))
    for number, (new, target, same) in enumerate(plan):
        if not same:
            target.parent.mkdir(parents=True, exist_ok=True)
            if target.exists() or target.is_symlink():
                shutil.move(target, staging / f".replaced-{number}")  # deleted with the staging folder
            shutil.move(new, target)
        print(f"{'already there' if same else 'installed'} {target}", flush=True)
    return [target for _, target, _ in plan]


def _tree(folder: Path) -> dict[str, str]:
    """What a folder holds, file by file (sha256) and link by link (target): the same artefact or not."""
    return {path.relative_to(folder).as_posix(): f"-> {os.readlink(path)}" if path.is_symlink() else _sha256(path)
            for path in _walk(folder)}


def _sha256(path: Path) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def check_kit_against_notebooks(manifest: dict[str, Any], config: CourseConfig | None = None) -> list[str]:
    """What the notebooks reuse (:func:`artefacts`) that the kit lacks; an empty list: it holds it all."""
    config = config or replace(load_config(), scale=manifest["scale"])
    packed = {entry["path"] for entry in manifest["artefacts"]
              if any(file["path"].startswith(entry["path"] + "/") for file in manifest["files"])}
    return [f"{relative} ({artefact.name}, notebook {', '.join(artefact.notebooks)})" for artefact in artefacts(config)
            if (relative := artefact.path.relative_to(config.workspace).as_posix()) not in packed]


def _main(argv: list[str]) -> int:
    parser = cli.parser("Build a workshop kit (every dataset and model the notebooks reuse), or install one.",
                        prog="python -m course_lib.kit")
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser("build", help="build what is missing, then pack it all into one .tar")
    build.add_argument("--scale", choices=SCALES, default=os.environ.get("COURSE_SCALE") or "workshop")
    build.add_argument("--output", type=Path, help="the archive (default: build/so100-workshop-kit-<scale>.tar)")
    install = commands.add_parser("install", help="check a kit and unpack it into the workspace")
    install.add_argument("kit", type=Path)
    install.add_argument("--scale", choices=SCALES, help="the scale the notebooks will run at (default: COURSE_SCALE)")
    install.add_argument("--force", action="store_true", help="replace artefacts that differ from the kit's")
    args = parser.parse_args(argv)
    if args.command == "build":
        build_kit(args.output or Path("build") / f"so100-workshop-kit-{args.scale}.tar", args.scale)
    else:
        install_kit(args.kit, scale=args.scale, force=args.force)
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli.run(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
