"""The workshop kit: built from small stand-ins of the real artefacts, installed, refused when damaged or crafted.

The stand-ins lie exactly where the course's own functions put the real artefacts (``kit.artefacts`` gives the
paths; only the builders are replaced), so these tests also check that a kit covers what the notebooks read.
"""

import hashlib
import io
import json
import os
import re
import tarfile
from dataclasses import replace
from pathlib import Path

import pytest

from course_lib import kit
from course_lib.config import load_config

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
# The course's calls that reuse what the workspace holds (or make it), and the workspace paths notebooks name.
REUSE_CALLS = re.compile(r"\b(ensure_(demonstrations|recorded|policy|base)|finetune|train_run|train)\(")
WORKSPACE_PATH = re.compile(r"\b(workspace|datasets_dir|checkpoints_dir|logs_dir)\s*/\s*f?\"([^\"]+)\"")
FOLDERS = {"workspace": "", "datasets_dir": "datasets/", "checkpoints_dir": "checkpoints/", "logs_dir": "logs/"}
LEFT_OUT = {  # workspace folders the notebooks name that a kit leaves out, and why
    "calibration_rig": "01 starts its simulated rig afresh (--reset) on every run",
    "calibration": "01 deletes the arms' calibrations and makes them again: calibrating is its lesson",
    "datasets/lerobot_record_demo": "02 deletes it and records it again on every run (seconds)",
    "datasets/teleop_demo": "02: the episode the learner teleoperates",
    "datasets/so100_pick_red": "02 only prints the command that records it on a real arm",
    "captured_images": "02: lerobot-find-cameras saves a frame of each camera it finds, on every run",
    "exports": "03 writes its HDF5 export on every run",
    "viz": "03 writes its Rerun recording on every run",
    "evaluate": "05 writes its positions file on every run",
    "logs": "05: the trials of the learner's real arm",
    "deployments": "06 logs the episodes it deploys",
}


def notebook_code(path: Path) -> str:
    return "\n".join("".join(cell["source"]) for cell in json.loads(path.read_text())["cells"]
                     if cell["cell_type"] == "code")


def stand_in(artefact: kit.Artefact):
    """A builder of a small artefact where the real one lies: a config naming absolute paths (as saved runs do),
    weights, and a checkpoint link like ``checkpoints/last``."""
    def build(progress: bool) -> Path:
        step = artefact.path / "checkpoints" / "000002"
        step.mkdir(parents=True, exist_ok=True)
        (artefact.path / "train_config.json").write_text(json.dumps(
            {"dataset_root": str(artefact.path), "backbone": str(kit.CHECKOUT / "data" / "smolvlm_tiny")}))
        (step / "model.safetensors").write_bytes(artefact.name.encode() * 500)
        if not (artefact.path / "checkpoints" / "last").is_symlink():
            (artefact.path / "checkpoints" / "last").symlink_to("000002")
        return artefact.path
    return build


@pytest.fixture
def stand_ins(tmp_path, monkeypatch):
    """The teacher's machine: its own workspace and checkout, every builder replaced by :func:`stand_in`."""
    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path / "teacher"))
    monkeypatch.setenv("COURSE_SCALE", "smoke")
    real = kit.artefacts
    monkeypatch.setattr(kit, "artefacts", lambda config: [replace(a, build=stand_in(a)) for a in real(config)])
    checkout = tmp_path / "teacher-checkout"
    for folder, marker in kit.SHIPPED_BASES.items():
        (checkout / folder).mkdir(parents=True)
        (checkout / folder / marker).write_text("{}")
    return checkout


@pytest.fixture
def built(stand_ins, tmp_path, monkeypatch) -> Path:
    with monkeypatch.context() as on_the_teachers_machine:
        on_the_teachers_machine.setattr(kit, "CHECKOUT", stand_ins)
        return kit.build_kit(tmp_path / "kit.tar", scale="smoke", progress=False)


def manifest_of(archive: Path) -> dict:
    with tarfile.open(archive) as tar:
        return json.loads(tar.extractfile(kit.MANIFEST).read())


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_kit_installs_every_file_into_a_fresh_workspace(built, tmp_path):
    manifest, student = manifest_of(built), tmp_path / "student"
    assert manifest["scale"] == "smoke" and manifest["course_version"]
    assert set(manifest["versions"]) == set(kit.VERSIONED_PACKAGES)
    assert all(set(entry) == {"path", "size", "sha256"} for entry in manifest["files"])

    installed = kit.install_kit(built, workspace=student)

    assert installed == [student / entry["path"] for entry in manifest["artefacts"]]
    for entry in manifest["files"]:
        path = student / entry["path"]
        if path.suffix != ".json":
            assert sha256(path) == entry["sha256"] and path.stat().st_size == entry["size"]
            continue
        saved = json.loads(path.read_text())  # the teacher's paths, pointed at this machine's
        assert saved["dataset_root"] == str(path.parent) and str(tmp_path / "teacher") not in path.read_text()
        assert saved["backbone"] == str(kit.CHECKOUT / "data" / "smolvlm_tiny")
    for entry in manifest["links"]:
        assert os.readlink(student / entry["path"]) == entry["target"] == "000002"
    assert not list(student.glob(".kit-install-*"))


def test_the_build_prints_each_artefact_and_a_final_line(stand_ins, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(kit, "CHECKOUT", stand_ins)
    kit.build_kit(tmp_path / "kit.tar", scale="smoke")
    lines = capsys.readouterr().out.splitlines()
    first = "datasets/so100_sim_pick_place_smoke missing, making it with ensure_demonstrations(config)"
    assert lines[0].startswith("[1/10] pick_place_dataset (notebook 02, 03): ") and lines[0].endswith(first)
    assert sum(line.startswith("packed ") for line in lines) == 10
    assert re.fullmatch(rf"kit={re.escape(str(tmp_path / 'kit.tar'))} size_mb=[\d.]+ build_s=\d+", lines[-1])


def test_installing_again_keeps_what_is_there_and_a_different_artefact_needs_force(built, tmp_path, capsys):
    student = tmp_path / "student"
    kit.install_kit(built, workspace=student)
    log = next(student.glob("checkpoints/*")) / "tensorboard" / "events"  # what a notebook's run adds
    log.parent.mkdir()
    log.write_text("a notebook ran")
    assert kit.install_kit(built, workspace=student)
    assert capsys.readouterr().out.count("already there") == len(manifest_of(built)["artefacts"])
    assert log.read_text() == "a notebook ran"
    weights = next(student.rglob("model.safetensors"))
    weights.write_bytes(b"the learner's own run")
    with pytest.raises(kit.KitError, match="--force"):
        kit.install_kit(built, workspace=student)
    assert weights.read_bytes() == b"the learner's own run"  # refused: nothing replaced
    kit.install_kit(built, workspace=student, force=True)
    assert weights.read_bytes() != b"the learner's own run"
    assert not list(student.glob(".kit-install-*"))


def test_a_corrupted_member_is_refused_and_nothing_is_installed(built, tmp_path):
    with tarfile.open(built) as tar:
        member = next(m for m in tar.getmembers() if m.name.endswith("model.safetensors"))
    with open(built, "r+b") as archive:  # one flipped byte, as a bad copy makes
        archive.seek(member.offset_data + 10)
        byte = archive.read(1)
        archive.seek(member.offset_data + 10)
        archive.write(bytes([byte[0] ^ 0xFF]))
    student = tmp_path / "student"
    with pytest.raises(kit.KitError, match=f"{re.escape(member.name)} fails its sha256.*copy it again"):
        kit.install_kit(built, workspace=student)
    assert list(student.iterdir()) == []


def crafted_kit(path: Path, member: tarfile.TarInfo, data: bytes = b"") -> Path:
    """A tar that looks like a kit (its manifest even lists the member) but holds ``member``."""
    manifest = {"kit_format": kit.KIT_FORMAT, "scale": "smoke", "course_version": "x", "versions": {},
                "built_in": {"workspace": "/teacher", "checkout": "/checkout"},
                "artefacts": [{"name": "x", "notebooks": [], "path": "datasets/x", "builder": ""}],
                "files": [{"path": member.name, "size": len(data), "sha256": ""}] if member.isfile() else [],
                "links": [{"path": member.name, "target": member.linkname}] if member.issym() else []}
    with tarfile.open(path, "w") as tar:
        member.size = len(data) if member.isfile() else 0
        tar.addfile(member, io.BytesIO(data))
        text = json.dumps(manifest).encode()
        info = tarfile.TarInfo(kit.MANIFEST)
        info.size = len(text)
        tar.addfile(info, io.BytesIO(text))
    return path


def link(name: str, target: str) -> tarfile.TarInfo:
    member = tarfile.TarInfo(name)
    member.type, member.linkname = tarfile.SYMTYPE, target
    return member


@pytest.mark.parametrize("member, says", [
    (tarfile.TarInfo("../evil"), "outside the workspace"),
    (tarfile.TarInfo("datasets/x/../../../evil"), "outside the workspace"),
    (tarfile.TarInfo("ABSOLUTE/evil"), "outside the workspace"),
    (link("datasets/x/evil", "../../../evil"), "leaves its artefact"),
    (link("datasets/x/evil", "ABSOLUTE/evil"), "leaves its artefact"),
])
def test_a_member_that_would_escape_the_workspace_is_refused(member, says, tmp_path, monkeypatch):
    monkeypatch.setenv("COURSE_SCALE", "smoke")
    member.name = member.name.replace("ABSOLUTE", str(tmp_path))
    member.linkname = member.linkname.replace("ABSOLUTE", str(tmp_path))
    workspace = tmp_path / "a" / "b" / "workspace"  # three levels down: ../../../evil would be tmp_path/evil
    with pytest.raises(kit.KitError, match=says):
        kit.install_kit(crafted_kit(tmp_path / "crafted.tar", member, b"pwned"), workspace=workspace)
    assert [path.name for path in tmp_path.rglob("*")] == ["crafted.tar"]  # no evil, not even a workspace


def test_a_kit_of_another_scale_is_refused(built, tmp_path):
    with pytest.raises(kit.KitError, match="is a smoke kit but the course runs at workshop.*COURSE_SCALE"):
        kit.install_kit(built, workspace=tmp_path / "student", scale="workshop")
    assert not (tmp_path / "student").exists()


def test_what_is_not_a_kit_is_refused_in_one_line(tmp_path, capsys):
    assert kit.main(["install", str(tmp_path / "missing.tar")]) == 2
    error = capsys.readouterr().err.splitlines()
    assert error[0].startswith(f"error: no kit at {tmp_path / 'missing.tar'}") and len(error) == 2  # + the hint
    (tmp_path / "notes.txt").write_text("not an archive")
    with pytest.raises(kit.KitError, match="not a workshop kit"):
        kit.install_kit(tmp_path / "notes.txt", workspace=tmp_path / "student")
    with tarfile.open(tmp_path / "plain.tar", "w") as tar:
        tar.add(tmp_path / "notes.txt", arcname="notes.txt")
    with pytest.raises(kit.KitError, match=f"holds no {kit.MANIFEST}"):
        kit.install_kit(tmp_path / "plain.tar", workspace=tmp_path / "student")


def test_a_link_out_of_its_artefact_is_not_packed(stand_ins, tmp_path, monkeypatch):
    monkeypatch.setattr(kit, "CHECKOUT", stand_ins)
    config = replace(load_config(), scale="smoke")
    first = kit.artefacts(config)[0].path
    (first / "checkpoints").mkdir(parents=True)
    (first / "checkpoints" / "elsewhere").symlink_to("../../../..")
    with pytest.raises(kit.KitError, match="links to ../../../.., outside"):
        kit.build_kit(tmp_path / "kit.tar", scale="smoke", progress=False)
    assert not list(tmp_path.glob("kit.tar*"))


def test_the_manifest_covers_every_artefact_the_notebooks_read(built, tmp_path):
    manifest = manifest_of(built)
    config = replace(load_config(), scale="smoke")
    assert kit.check_kit_against_notebooks(manifest, config) == []
    manifest["artefacts"] = [entry for entry in manifest["artefacts"] if entry["name"] != "act_camera_untrained"]
    assert kit.check_kit_against_notebooks(manifest, config) == [
        "checkpoints/act_camera_untrained_smoke (act_camera_untrained, notebook 05)"]


def test_every_workspace_path_a_notebook_names_is_in_the_kit_or_left_out_on_purpose():
    config = replace(load_config(), scale="smoke")
    packed = {artefact.path.relative_to(config.workspace).as_posix() for artefact in kit.artefacts(config)}
    reusing, named = set(), set()
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        code = notebook_code(path)
        if REUSE_CALLS.search(code):
            reusing.add(path.name.split("_")[0])
        for folder, name in WORKSPACE_PATH.findall(code):
            named.add(FOLDERS[folder] + name.replace("{config.scale}", config.scale))
    runs = {Path(name).name.removesuffix("_smoke") for name in named}
    assert {"act_camera", "act_privileged", "act_camera_untrained"} <= runs  # the scan finds what it must
    unexplained = {n for n in named if n not in packed and n not in LEFT_OUT and n.split("/")[0] not in LEFT_OUT}
    assert unexplained == set()
    assert reusing == {notebook for artefact in kit.artefacts(config) for notebook in artefact.notebooks}
    assert {"00", "01"}.isdisjoint(reusing)


def test_the_kits_paths_are_where_the_course_builds(tmp_path, monkeypatch):
    """Cheap checks with the course's own builders (the build checks every one of them the same way)."""
    import course_lib.vla.train
    from course_lib.deploy.session import camera_run_dir
    from course_lib.vla.study import SHIPPED_BASE

    monkeypatch.setenv("COURSE_WORKSPACE", str(tmp_path))
    config = replace(load_config(), scale="smoke")
    found = {artefact.name: artefact for artefact in kit.artefacts(config)}
    assert found["act_camera"].path == camera_run_dir(config)  # what notebooks 05 and 06 reuse
    assert found["smolvla_base"].build(False) == found["smolvla_base"].path  # copies the shipped base (2 MB)
    trained = []
    monkeypatch.setattr(course_lib.vla.train, "train_vla", lambda run, progress: trained.append(run.output_dir))
    found["vla_lora"].build(False)
    assert trained == [found["vla_lora"].path] and SHIPPED_BASE.is_dir()
