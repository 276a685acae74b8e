"""Rebuilding a parquet footer that was never written, from the page headers that were."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from course_lib.salvage.thrift import I16, I32, I64, LIST, STRUCT, ThriftError, ThriftReader, ThriftWriter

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


