"""Salvage what a killed ``lerobot-record`` (or a damaged file) left of a LeRobot v3 dataset.

``python -m course_lib.salvage DATASET_ROOT``

LeRobot's writer keeps two parquet files open for a whole recording session and writes their
footers (the index without which pyarrow reads nothing) only in ``finalize()``. A session that is
killed (SIGKILL, out of memory, a crash, a power cut) therefore leaves, measured with LeRobot 0.6.1:

* ``data/.../file-000.parquet`` with every saved episode as one complete row group, but no footer;
* no ``meta/episodes`` at all (its rows are buffered ten at a time, and even a flushed batch sits
  in a footer-less file);
* ``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet`` complete, up to the last
  saved episode;
* ``videos/.../file-000.mp4`` complete and playable, one frame per saved frame (each episode is
  appended through a temporary file);
* leftovers of the episode in progress: ``images/`` (PNG frames) or a ``tmp*`` folder (a partial
  video), depending on ``--dataset.streaming_encoding``.

``lerobot-record --resume=true`` cannot continue such a dataset: without ``meta/episodes`` LeRobot
looks for it on the Hub and fails. But the data is there, so this module rebuilds each lost
footer from the page headers (parquet's pages describe themselves; only the footer is lost),
keeps every episode whose rows and video frames are complete, and writes them with LeRobot's own
writer into a new, finalized dataset at the same root. The original folder is moved aside to
``<root>.damaged-<time>`` first, never deleted.
"""

from __future__ import annotations

import json
import shutil
import struct
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.utils.constants import DEFAULT_FEATURES
from lerobot.utils.utils import SuppressProgressBars

from course_lib.datasets import load_local_dataset, parquet_problem

AVOID_IT_NEXT_TIME = (
    "To lose less next time: record in several shorter `lerobot-record` sessions and append each "
    "with `--resume=true` (a session that ends normally, or by Ctrl-C, Esc or q, is finalized), or "
    "use the course's fast recorder (`record_demonstrations`), which saves crash-safely after each "
    "episode."
)


# ── Thrift compact protocol: the encoding of parquet footers and page headers ───────────────

STOP, TRUE, FALSE, BYTE, I16, I32, I64, DOUBLE, BINARY, LIST, SET, MAP, STRUCT = range(13)


class ThriftError(ValueError):
    """Bytes that are not (or no longer) a thrift struct: cut off, or garbage."""


class ThriftReader:
    """Decode compact-protocol structs into ``{field_id: (type, value)}`` dictionaries.

    Generic on purpose: the footer can be re-encoded byte for byte by :class:`ThriftWriter`
    without a copy of parquet's schema definitions. Garbage (the bytes after a cut) raises
    :class:`ThriftError`, never anything else.
    """

    MAX_DEPTH = 32  # parquet nests four levels; garbage could nest until the stack overflows

    def __init__(self, data: bytes, pos: int = 0):
        self.data, self.pos, self.depth = data, pos, 0

    def take(self, size: int) -> bytes:
        if size < 0 or self.pos + size > len(self.data):
            raise ThriftError("thrift data ends early")
        self.pos += size
        return bytes(self.data[self.pos - size : self.pos])

    def byte(self) -> int:
        return self.take(1)[0]

    def varint(self) -> int:
        shift = result = 0
        while True:
            byte = self.byte()
            result |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return result

    def zigzag(self) -> int:
        n = self.varint()
        return (n >> 1) ^ -(n & 1)

    def value(self, ctype: int):
        if ctype in (TRUE, FALSE):  # a boolean inside a list is a byte of its own
            return self.byte() == TRUE
        if ctype == BYTE:
            return self.byte()
        if ctype in (I16, I32, I64):
            return self.zigzag()
        if ctype == DOUBLE:
            return struct.unpack("<d", self.take(8))[0]
        if ctype == BINARY:
            return self.take(self.varint())
        if ctype in (LIST, SET):
            header = self.byte()
            size, item_type = header >> 4, header & 0x0F
            size = self.varint() if size == 15 else size
            return item_type, [self.value(item_type) for _ in range(size)]
        if ctype == STRUCT:
            return self.struct()
        raise ThriftError(f"unsupported thrift type {ctype}")

    def struct(self) -> dict[int, tuple[int, object]]:
        self.depth += 1
        if self.depth > self.MAX_DEPTH:
            raise ThriftError("thrift structs nested too deep")
        fields, last = {}, 0
        while (header := self.byte()) != STOP:
            ctype, delta = header & 0x0F, header >> 4
            field_id = last + delta if delta else self.zigzag()
            fields[field_id] = (ctype, ctype == TRUE) if ctype in (TRUE, FALSE) else (ctype, self.value(ctype))
            last = field_id
        self.depth -= 1
        return fields


class ThriftWriter:
    """Encode what :class:`ThriftReader` decodes (the inverse, for writing a rebuilt footer)."""

    def __init__(self):
        self.out = bytearray()

    def varint(self, n: int) -> None:
        while n > 0x7F:
            self.out.append(n & 0x7F | 0x80)
            n >>= 7
        self.out.append(n)

    def value(self, ctype: int, value) -> None:
        if ctype in (TRUE, FALSE):
            self.out.append(TRUE if value else FALSE)
        elif ctype == BYTE:
            self.out.append(value & 0xFF)
        elif ctype in (I16, I32, I64):
            self.varint((value << 1) ^ (value >> 63))
        elif ctype == DOUBLE:
            self.out += struct.pack("<d", value)
        elif ctype == BINARY:
            self.varint(len(value))
            self.out += value
        elif ctype in (LIST, SET):
            item_type, items = value
            self.out.append(min(len(items), 15) << 4 | item_type)
            if len(items) >= 15:
                self.varint(len(items))
            for item in items:
                self.value(item_type, item)
        elif ctype == STRUCT:
            self.struct(value)
        else:
            raise ValueError(f"unsupported thrift type {ctype}")

    def struct(self, fields: dict[int, tuple[int, object]]) -> None:
        last = 0
        for field_id in sorted(fields):
            ctype, value = fields[field_id]
            wire_type = (TRUE if value else FALSE) if ctype in (TRUE, FALSE) else ctype
            if 0 < field_id - last <= 15:
                self.out.append((field_id - last) << 4 | wire_type)
            else:
                self.out.append(wire_type)
                self.value(I16, field_id)
            if ctype not in (TRUE, FALSE):
                self.value(ctype, value)
            last = field_id
        self.out.append(STOP)


# ── Parquet: rebuilding a lost footer ───────────────────────────────────────────────────────

DICTIONARY_PAGE = 2
DATA_PAGES = (0, 3)  # DATA_PAGE and DATA_PAGE_V2
PAGE_HEADER_FIELD = {0: 5, 2: 7, 3: 8}  # page type -> field holding its own header


@dataclass
class Page:
    offset: int
    end: int
    kind: int
    num_values: int
    uncompressed: int  # header included, as the footer counts it
    encodings: set[int]


def parse_page(data: bytes, pos: int) -> Page:
    """The page whose header starts at ``pos``; a cut-off or garbled one raises (see read_pages)."""
    reader = ThriftReader(data, pos)
    header = reader.struct()
    kind = header[1][1]
    detail = header[PAGE_HEADER_FIELD[kind]][1]
    uncompressed, end = header[2][1], reader.pos + header[3][1]
    if end > len(data) or end <= reader.pos:
        raise ThriftError("page body cut off")
    if kind == 3:  # a v2 data page names only its value encoding (field 4); levels are RLE
        encodings = {detail[4][1], 3}
    else:
        encodings = {value for key, (ctype, value) in detail.items() if ctype == I32 and key in (2, 3, 4)}
    return Page(pos, end, kind, detail[1][1], reader.pos - pos + uncompressed, encodings)


def read_pages(data: bytes) -> list[Page]:
    """The complete pages of a parquet file, in order, up to the first one cut off or garbled."""
    pages, pos = [], 4  # after the "PAR1" magic
    while pos < len(data):
        try:
            pages.append(parse_page(data, pos))
        except (ThriftError, KeyError, TypeError, AttributeError):  # what garbage in a header raises
            break
        pos = pages[-1].end
    return pages


def column_chunks(pages: list[Page]) -> list[list[Page]]:
    """Group pages into column chunks: pyarrow starts each chunk with its dictionary page."""
    chunks: list[list[Page]] = []
    for page in pages:
        if page.kind == DICTIONARY_PAGE or not chunks:
            chunks.append([])
        chunks[-1].append(page)
    return chunks


def leaf_widths(data_type: pa.DataType) -> list[int | None]:
    """Values each leaf column holds per row (None where lists vary in length)."""
    if pa.types.is_fixed_size_list(data_type):
        return [w * data_type.list_size if w else None for w in leaf_widths(data_type.value_type)]
    if pa.types.is_struct(data_type):
        return [w for child in data_type for w in leaf_widths(child.type)]
    if pa.types.is_list(data_type) or pa.types.is_large_list(data_type):
        return [None for _ in leaf_widths(data_type.value_type)]
    return [1]


def template_footer(schema: pa.Schema) -> dict:
    """The footer pyarrow writes for this schema (one empty row group): the schema, the column
    types and paths, the compression LeRobot uses; only the row groups are missing."""
    sink = pa.BufferOutputStream()
    pq.write_table(schema.empty_table(), sink, compression="snappy")
    data = sink.getvalue().to_pybytes()
    length = int.from_bytes(data[-8:-4], "little")
    return ThriftReader(data[-8 - length : -8]).struct()


def row_group(chunks: list[list[Page]], template_columns: list[dict], widths: list, ordinal: int) -> dict | None:
    """The footer entry of one row group, or None when its chunks do not hold whole rows."""
    counts = [sum(page.num_values for page in chunk if page.kind in DATA_PAGES) for chunk in chunks]
    if 0 in counts:  # a chunk cut off after its dictionary page
        return None
    known = [(count, width) for count, width in zip(counts, widths) if width]
    if not known or known[0][0] % known[0][1]:
        return None
    rows = known[0][0] // known[0][1]
    if any(count != rows * width for count, width in known):
        return None
    columns = [column_chunk(chunk, template[3][1], count) for chunk, template, count in
               zip(chunks, template_columns, counts)]
    return {1: (LIST, (STRUCT, columns)),
            2: (I64, sum(page.uncompressed for chunk in chunks for page in chunk)),
            3: (I64, rows), 5: (I64, chunks[0][0].offset),
            6: (I64, chunks[-1][-1].end - chunks[0][0].offset), 7: (I16, ordinal)}


def column_chunk(chunk: list[Page], template: dict, num_values: int) -> dict:
    data_pages = [page for page in chunk if page.kind in DATA_PAGES]
    metadata = {1: template[1], 2: (LIST, (I32, sorted(set().union(*(p.encodings for p in chunk))))),
                3: template[3], 4: template[4], 5: (I64, num_values),
                6: (I64, sum(page.uncompressed for page in chunk)),
                7: (I64, chunk[-1].end - chunk[0].offset), 9: (I64, data_pages[0].offset)}
    if chunk[0].kind == DICTIONARY_PAGE:
        metadata[11] = (I64, chunk[0].offset)
    return {2: (I64, chunk[0].offset), 3: (STRUCT, metadata)}


def recover_row_groups(path: Path, schema: pa.Schema) -> pa.Table | None:
    """The complete row groups of a parquet file whose footer is missing, or None if there are none.

    Works for the files LeRobot writes (pyarrow, snappy, dictionary-encoded columns) when
    ``schema`` is the one they were written with; the result is read back by pyarrow, so a wrong
    guess fails here rather than later. (Snappy has no checksum: bytes changed inside a page may
    still decode, to wrong numbers. A kill or a truncation only ever removes the end.)
    """
    data = Path(path).read_bytes()
    if data[:4] != b"PAR1":
        return None
    footer = template_footer(schema)
    template_columns = footer[4][1][1][0][1][1][1]
    widths = [w for f in schema for w in leaf_widths(f.type)]
    chunks = column_chunks(read_pages(data))
    groups = []
    for start in range(0, len(chunks) - len(widths) + 1, len(widths)):
        group = row_group(chunks[start : start + len(widths)], template_columns, widths, len(groups))
        if group is None:
            break
        groups.append(group)
    if not groups:
        return None
    footer[3] = (I64, sum(group[3][1] for group in groups))
    footer[4] = (LIST, (STRUCT, groups))
    writer = ThriftWriter()
    writer.struct(footer)
    end = groups[-1][5][1] + groups[-1][6][1]
    repaired = data[:end] + bytes(writer.out) + len(writer.out).to_bytes(4, "little") + b"PAR1"
    return leading_row_groups(repaired)


def leading_row_groups(parquet_bytes: bytes) -> pa.Table | None:
    """The row groups that pyarrow reads, up to the first it cannot (the rows after it would leave a gap)."""
    tables = []
    try:
        parquet = pq.ParquetFile(pa.BufferReader(parquet_bytes))
        for index in range(parquet.num_row_groups):
            tables.append(parquet.read_row_group(index))
    except (pa.ArrowException, OSError):
        pass
    return pa.concat_tables(tables) if tables else None


# ── What survived ───────────────────────────────────────────────────────────────────────────


@dataclass
class SalvageReport:
    """What was found, what was kept, and where the original folder now is."""

    root: Path
    salvaged: bool = False
    episodes: int = 0
    frames: int = 0
    moved_to: Path | None = None
    findings: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [f"Dataset {self.root}", *(f"  - {line}" for line in self.findings)]
        if self.salvaged:
            lines.append(f"Salvaged {self.episodes} episodes ({self.frames} frames) into a finalized dataset at "
                         f"{self.root}; the original files are kept at {self.moved_to}. Check it in notebook 03; "
                         f"append more with `lerobot-record ... --resume=true`.")
        return "\n".join(lines)


class NothingToSalvage(RuntimeError):
    """Nothing could be recovered: the message says why, ``report`` what was found."""

    def __init__(self, reason: str, report: SalvageReport):
        super().__init__(reason)
        self.report = report


def read_or_recover(path: Path, schema: pa.Schema) -> tuple[pa.Table | None, str]:
    """One data file's rows, and what happened to it, for the report."""
    try:
        return pq.read_table(path), "intact"
    except (pa.ArrowException, OSError) as error:
        problem = str(error)
    table = recover_row_groups(path, schema)
    if table is None:
        return None, f"unreadable ({problem}) and no complete row group in it; its episodes are lost"
    return table, f"unreadable ({problem}); {table.num_rows} frames recovered from its complete row groups"


def read_data(root: Path, features: dict, report: SalvageReport) -> pa.Table | None:
    """Every readable row of ``data/``, in file order, up to the first file with nothing readable."""
    schema = get_hf_features_from_features(features).arrow_schema
    tables = []
    for path in sorted(Path(root, "data").rglob("*.parquet")):
        table, outcome = read_or_recover(path, schema)
        report.findings.append(f"{path.relative_to(root)}: {outcome}")
        if table is None:
            break  # later files would leave a gap in the frame and video order
        tables.append(table)
    return pa.concat_tables(tables) if tables else None


def column(table: pa.Table, key: str, shape: tuple) -> np.ndarray:
    """One column as a ``(rows, *shape)`` array (LeRobot stores vectors as fixed-size lists)."""
    values = table.column(key).combine_chunks()
    while pa.types.is_fixed_size_list(values.type):
        values = values.flatten()
    return values.to_numpy(zero_copy_only=False).reshape(len(table), *shape)


def complete_episodes(table: pa.Table) -> list[tuple[int, int, int]]:
    """``(episode_index, first_row, end_row)`` of each episode whose frames run 0, 1, … without a gap."""
    table = table.sort_by("index")
    episodes = column(table, "episode_index", ())
    frame_index = column(table, "frame_index", ())
    starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]])
    ends = np.r_[starts[1:], len(episodes)]
    return [(int(episodes[s]), int(s), int(e)) for s, e in zip(starts, ends)
            if np.array_equal(frame_index[s:e], np.arange(e - s))]


def video_frames(root: Path, key: str) -> Iterator[np.ndarray]:
    """Frames of one camera across its video files in order, stopping at the first unreadable one."""
    for path in sorted(Path(root, "videos", key).rglob("*.mp4")):
        try:
            with av.open(str(path)) as container:
                for frame in container.decode(video=0):
                    yield frame.to_ndarray(format="rgb24")
        except (av.FFmpegError, OSError):
            return


# ── Writing what can be kept ────────────────────────────────────────────────────────────────


def load_survivors(root: Path, report: SalvageReport) -> tuple[dict, pd.DataFrame, pa.Table]:
    """info.json, the tasks and the data rows, or :class:`NothingToSalvage` naming what is missing."""
    try:
        info = json.loads(Path(root, "meta/info.json").read_text())
    except (OSError, ValueError) as error:
        raise NothingToSalvage(f"meta/info.json is unreadable ({error}): without it the features are unknown",
                               report) from error
    # JSON has no tuples, and LeRobot tells a scalar column from a list by `shape == (1,)`.
    info["features"] = {key: {**ft, "shape": tuple(ft["shape"])} for key, ft in info["features"].items()}
    if any(ft["dtype"] == "image" for ft in info["features"].values()):
        raise NothingToSalvage("this dataset stores images inside the parquet files (--dataset.video=false), "
                               "which salvage does not handle", report)
    if parquet_problem(Path(root, "meta/tasks.parquet"), read_all=True):
        raise NothingToSalvage("meta/tasks.parquet is missing or unreadable: the task of each frame is unknown",
                               report)
    tasks = pd.read_parquet(Path(root, "meta/tasks.parquet"))
    report.findings.append(f"meta/info.json: {info['total_episodes']} episodes, {info['total_frames']} frames saved")
    report.findings.append(f"meta/tasks.parquet: {len(tasks)} task(s)")
    episodes_dir = Path(root, "meta/episodes")
    report.findings.append("meta/episodes: " + ("present (not needed: rebuilt from the data)" if episodes_dir.exists()
                                                  else "missing (written only by finalize), rebuilt from the data"))
    leftovers = [p.name for p in [Path(root, "images"), *Path(root).glob("tmp*")] if any(p.rglob("*.*"))]
    if leftovers:
        report.findings.append(f"{', '.join(leftovers)}: frames of the episode in progress, never saved; lost")
    table = read_data(root, info["features"], report)
    if table is None or table.num_rows == 0:
        raise NothingToSalvage("no data file holds a complete episode (the recording stopped before its first "
                               "save, or the damage took them all)", report)
    return info, tasks, table


def create_like(info: dict, root: Path, repo_id: str) -> LeRobotDataset:
    """An empty dataset with the damaged one's features, written as ``lerobot-record`` writes."""
    features = {key: ft for key, ft in info["features"].items() if key not in DEFAULT_FEATURES}
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    return LeRobotDataset.create(repo_id, info["fps"], features=features, root=root, robot_type=info.get("robot_type"),
                                 use_videos=has_video, streaming_encoding=has_video, encoder_threads=1)


def copy_episode(dataset: LeRobotDataset, rows: range, columns: dict, tasks: list[str], cameras: dict) -> bool:
    """Add one episode's frames and save it; False (and nothing saved) when a camera runs out of frames."""
    for row in rows:
        images = {key: next(frames, None) for key, frames in cameras.items()}
        if any(image is None for image in images.values()):
            dataset.clear_episode_buffer()
            return False
        dataset.add_frame({**{key: values[row] for key, values in columns.items()}, **images, "task": tasks[row]})
    dataset.save_episode()
    return True


def write_episodes(info: dict, tasks: pd.DataFrame, table: pa.Table, staging: Path, repo_id: str,
                   report: SalvageReport) -> None:
    """Copy each complete episode, in order, while every camera still has its frames."""
    table = table.sort_by("index")
    features = {key: ft for key, ft in info["features"].items() if key not in DEFAULT_FEATURES}
    cameras = {key: video_frames(report.root, key) for key, ft in features.items() if ft["dtype"] == "video"}
    columns = {key: column(table, key, ft["shape"]) for key, ft in features.items() if ft["dtype"] != "video"}
    task_of = {int(index): task for task, index in tasks["task_index"].items()}
    frame_tasks = [task_of[int(index)] for index in column(table, "task_index", ())]
    dataset = create_like(info, staging, repo_id)
    with SuppressProgressBars():
        for episode, start, end in complete_episodes(table):
            if not copy_episode(dataset, range(start, end), columns, frame_tasks, cameras):
                report.findings.append(f"episode {episode} and any later: their video frames are missing; lost")
                break
            report.episodes += 1
            report.frames += end - start
    dataset.finalize()


def salvage(root: Path) -> SalvageReport:
    """Rebuild a loadable dataset at ``root`` from what survived; keep the original aside.

    Raises :class:`NothingToSalvage` (leaving ``root`` untouched) when no episode can be kept.
    """
    root = Path(root).resolve()
    report = SalvageReport(root)
    if not root.is_dir():
        raise NothingToSalvage("there is no such folder", report)
    try:
        load_local_dataset(root)
        report.findings.append("it loads as it is: nothing to salvage")
        return report
    except (OSError, ValueError) as error:  # missing or damaged files, or a fall-back to the Hub
        report.findings.append(f"it does not load ({type(error).__name__}); looking at each file")
    info, tasks, table = load_survivors(root, report)
    staging = root.with_name(root.name + ".salvage-partial")
    shutil.rmtree(staging, ignore_errors=True)  # only ever a previous, failed run of this command
    try:
        write_episodes(info, tasks, table, staging, f"local/{root.name}", report)
        if report.episodes == 0:
            raise NothingToSalvage("no episode has both complete data rows and complete video frames", report)
        load_local_dataset(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    report.moved_to = root.with_name(f"{root.name}.damaged-{time.strftime('%Y%m%d-%H%M%S')}")
    root.rename(report.moved_to)
    staging.rename(root)
    report.salvaged = True
    return report


def main(argv: list[str] | None = None) -> int:
    """Command line: exit 0 when the dataset loads (as it was or salvaged), 1 when nothing could be kept."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0].startswith("-"):
        print("usage: python -m course_lib.salvage DATASET_ROOT", file=sys.stderr)
        return 2
    try:
        report = salvage(Path(argv[0]))
    except NothingToSalvage as error:
        print(f"{error.report}\nNothing can be salvaged: {error}. The folder was left as it was. Record the "
              f"episodes again.\n{AVOID_IT_NEXT_TIME}")
        return 1
    print(report)
    if report.salvaged:
        print(AVOID_IT_NEXT_TIME)
    return 0


if __name__ == "__main__":
    sys.exit(main())
