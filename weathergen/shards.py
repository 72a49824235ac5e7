"""The shard format: HDF5 files of paired clean/degraded images, their writer and their reader.

One shard holds a run of consecutive frames of one split. Datasets (one image per chunk):

    clean        uint8   N_clean x H x W x 3   RGB
    degraded     uint8   N x H x W x 3         RGB
    clean_index  int64   N                     row of ``clean`` each degraded image pairs with
    depth        float32 N_clean x H x W       dense z-depth (m) the haze used, +inf = far
    depth_gt     float32 N_clean x H x W       sparse LiDAR depth (m), 0 = no point   (KITTI)
    lanes        int32   N_clean x 6 x R       lane x at each h_sample row, -2 = none  (TuSimple)
    h_samples    int32   N_clean x R           rows of the lane points, -2 = padding   (TuSimple)
    boxes        struct  N_boxes               one row per labelled object, its clean frame's
                                               row in ``clean_index``, ascending (KITTI object;
                                               boxes.BOX_DTYPE: 2D box in output px,
                                               3D box in metres)
    intrinsics   float64 N_clean x 4           fx, fy, cx, cy at the output size
    frame_index  int64   N_clean               index of the frame in its split list
    frame_seed   uint64  N_clean               seed every variant's parameters came from
    params       struct  N                     one row per degraded image (sampling.PARAMS_DTYPE)
    source       str     N_clean               path of the clean image within the dataset root
    depth_record struct  N_clean               where each frame's depth came from
                                               (:data:`DEPTH_RECORD_DTYPE`; format 1.1 on)
    sequence_id  bytes   N_clean               the frame's sequence (drive, clip, sub-folder;
                                               UTF-8, fixed width)   (format 1.4, --sequences)
    sequence     struct  N                     per degraded image: sequence seed, frame number and
                                               time, the weather dynamics' parameters
                                               (sequences.SEQUENCE_DTYPE) (format 1.4, --sequences)

Attributes: split, dataset, size (W, H), camera (JSON), config (JSON), version (of weathergen),
format_version (``MAJOR.MINOR`` of this layout), skipped (JSON). Readers refuse a shard or manifest
of another major format version (:func:`check_format`); a minor version only adds to the layout
(1.1: ``depth_record``; a 1.0 shard reads with every frame's depth source ``"unknown"``; 1.2:
the content digest; 1.3: the whole-file checksum; 1.4: ``sequence_id`` and ``sequence``, written
only by a run with sequence-coherent weather, whose shards were the only ones that said 1.4;
1.5: ``params`` gains ``f_number`` and ``focus_m``, the lens each variant was seen through
(:class:`~weathergen.sampling.OpticsParams`). Every shard written now says 1.5, with
``sequence_id`` and ``sequence`` exactly when its run has sequences (its ``config`` says so).
Older shards still read: their rows are given the two fields with the shard camera's own lens
(f/6 focused at 6 m), the lens they were rendered with, and replay as before).
Every dataset but ``source`` (variable-length strings, which HDF5 cannot filter) stores a
Fletcher-32 checksum per chunk: the reader raises ShardError naming the shard and the image for a
chunk that does not match, where the codec alone would decode damaged bytes to noise.
From format 1.2 a content digest (``content_sha256``) covers every attribute and dataset as
read; from format 1.3 the file starts with a 512-byte userblock holding a whole-file checksum
(:data:`USERBLOCK`), so that every byte is checked at open, those HDF5 ignores on reading too.
A ``manifest.json`` beside the shards lists them with counts and SHA-256 checksums; it is written
last, atomically. Nothing here imports torch: :func:`open_shards` is the reader ``enhance`` uses.

A run split into array-job parts (``--num-shards N --shard-index I``) writes, per part, its
shards and ``manifest-part-I-of-N.json`` (the whole run's plan, the part's tasks and shards);
:func:`merge` checks that the parts belong together and cover the plan exactly once, gathers
the shard files into one folder and writes the ``manifest.json`` a single run would have written.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np

from runkit.atomicio import atomic_write_text, sha256_file, space_errors, temp_path
from runkit.runlock import FolderLock
from weathergen.boxes import BOX_DTYPE
from weathergen.paths import leaves_folder
from weathergen.sampling import OPTICS_FIELDS, PARAMS_DTYPE, upgrade_rows
from weathergen.sequences import SEQUENCE_DTYPE, SEQUENCE_ID_BYTES

MANIFEST = "manifest.json"
PART_GLOB = "manifest-part-*-of-*.json"
_PART_RE = re.compile(r"manifest-part-(\d+)-of-(\d+)\.json")
FORMAT_VERSION = "1.5"  # MAJOR.MINOR of the shard and manifest layout (module docstring)
SEQUENCES_SINCE = (1, 4)  # 1.4: only sequence shards; from 1.5 those of a run with sequences
OPTICS_SINCE = (1, 5)  # the format version from which ``params`` has the lens of each variant
FORMAT_MAJOR = 1  # the major version this reader reads
DEPTH_RECORD_SINCE = (1, 1)  # the format version from which every shard has ``depth_record``
DIGEST_SINCE = (1, 2)  # the format version from which every shard carries its content digest
CHECKSUM_SINCE = (1, 3)  # the format version from which every shard carries a file checksum
# The whole-file checksum (format 1.3 on): the HDF5 file starts after a userblock of
# ``USERBLOCK`` bytes, which holds a fixed header, written after HDF5 closed the file and
# before it is renamed into place: ``FILE_MAGIC`` (16 bytes), the format version (ASCII,
# NUL-padded to 8), ``b"sha256"`` (NUL-padded to 8), the number of bytes after the userblock
# (uint64, little-endian) and the SHA-256 (32 bytes) of the header's first 40 bytes followed by
# every byte after the userblock; the rest of the userblock is zero. Checked whenever a shard
# is opened: with the content digest it means every byte of a shard is checked, those HDF5
# ignores on reading too (reference counts, sibling addresses, padding, free space).
USERBLOCK = 512
FILE_MAGIC = b"weathergen shard"
_HEAD_FIELDS = 40  # magic, format, algorithm, length: what the checksum covers of the header
_HEAD = _HEAD_FIELDS + 32  # and the SHA-256
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
# The content digest (format 1.2 on): ``content_digests`` is a JSON table, one SHA-256 per
# attribute and per dataset (:func:`content_digests`), ``content_sha256`` the SHA-256 of that
# table's text; the manifest lists ``content_sha256`` too. Checked whenever a shard is opened.
DIGEST_ATTR = "content_sha256"
DIGEST_TABLE_ATTR = "content_digests"
# The image-sized datasets: their digest covers each chunk's place, stored size, filter mask and
# Fletcher-32 value (read from the file, 4 bytes a chunk), not its decoded pixels, so opening a
# shard stays cheap; the pixels are covered by that Fletcher-32, which HDF5 checks on every read.
BULK = ("clean", "degraded", "depth", "depth_gt")
REDO = "rerun the synth that wrote it to redo the shard"  # how every damaged shard is mended
_SHARD_NAME = re.compile(r"(.+)-(\d{5,})\.h5")
ENTRY_KEYS = {"file": str, "split": str, "n_clean": int, "n_degraded": int, "sha256": str}
REQUIRED = ("clean", "degraded", "clean_index", "depth", "params", "source", "intrinsics")
REQUIRED_ATTRS = ("split", "dataset", "size", "camera", "config", "version")
COMPRESSIONS = ("zstd", "lz4", "gzip", "none")
# A Fletcher-32 checksum per chunk, over the bytes as stored (after the codec): a damaged chunk
# fails to read instead of decoding to garbage. Cost: benchmarks/bench_shards.py.
CHECKSUM = {"fletcher32": True}
# The writer's chunk cache (bytes): none. Every chunk is written once, whole (the small
# datasets' rows are staged a chunk at a time, ShardWriter._stage) and flushed at once, so a
# cache would only add a copy of each image (HDF5's default 8 MiB holds a frame's: 1.5-2 ms
# CPU more a 1024 x 512 KITTI frame, benchmarks/bench_shards.py --writer). The bytes are the
# same (tests/test_shard_writer.py).
WRITE_CHUNK_CACHE = 0

# Where a frame's depth came from, one row per clean frame: the ``Frame.extra`` entries of the
# adapters under the same names. depth_source: lidar, stereo, lidar+stereo, file, prior, model,
# scene (the demo's exact geometry) or unknown (the adapter did not say; every frame of a shard
# older than format 1.1). horizon_v: the horizon row the ground prior used, pixels at the
# shard's size; horizon_source: how it was found (image, principal point, given).
# depth_model_*: the learned model's kind and the scale, shift and residual of its fit, as the
# adapter reports them (weathergen.depth; a kind with a NaN scale on a "prior" frame: the fit
# failed and the frame kept the prior). NaN / "" where a field does not apply. Fixed-width
# ASCII text, so that the chunks carry a checksum like every other numeric dataset.
DEPTH_TEXT_BYTES = 32
DEPTH_RECORD_DTYPE = np.dtype(
    [
        ("depth_source", f"S{DEPTH_TEXT_BYTES}"),
        ("horizon_v", "<f8"),
        ("horizon_source", f"S{DEPTH_TEXT_BYTES}"),
        ("depth_model_kind", f"S{DEPTH_TEXT_BYTES}"),
        ("depth_model_scale", "<f8"),
        ("depth_model_shift", "<f8"),
        ("depth_model_residual", "<f8"),
        ("depth_model_fallback", f"S{DEPTH_TEXT_BYTES}"),  # why a model's fit was refused
    ]
)
UNKNOWN_DEPTH_SOURCE = "unknown"


def depth_record_row(extra: dict, where: str | os.PathLike = "frame") -> np.ndarray:
    """One :data:`DEPTH_RECORD_DTYPE` row from a frame's ``extra`` dict (other keys ignored;
    a missing ``depth_source`` is ``"unknown"``, a missing or None number NaN). ValueError
    naming ``where`` for text that is not ASCII or longer than :data:`DEPTH_TEXT_BYTES`."""
    row = np.zeros(1, DEPTH_RECORD_DTYPE)
    for name in DEPTH_RECORD_DTYPE.names or ():
        value = extra.get(name)
        if DEPTH_RECORD_DTYPE[name].kind == "S":
            if value is None:
                value = UNKNOWN_DEPTH_SOURCE if name == "depth_source" else ""
            try:
                text = str(value).encode("ascii")
            except UnicodeEncodeError:
                raise ValueError(f"{where}: {name} {value!r} is not ASCII text") from None
            if len(text) > DEPTH_TEXT_BYTES:
                raise ValueError(
                    f"{where}: {name} {value!r} is longer than {DEPTH_TEXT_BYTES} bytes"
                )
            row[name] = text
        else:
            row[name] = np.nan if value is None else float(value)
    return row


def depth_record_dict(row: np.void) -> dict:
    """A :data:`DEPTH_RECORD_DTYPE` row as a dict: text as str, numbers as float (NaN = does
    not apply)."""
    out: dict = {}
    for name in DEPTH_RECORD_DTYPE.names or ():
        value = row[name]
        out[name] = value.decode("ascii") if isinstance(value, bytes) else float(value)
    return out


def _version_tuple(value) -> tuple[int, int]:
    """(major, minor) of a ``format_version`` attribute (None or unparsable: (1, 0))."""
    text = value.decode() if isinstance(value, bytes) else str(value)
    m = re.fullmatch(r"(\d+)(?:\.(\d+))?", text.strip()) if value is not None else None
    return (int(m[1]), int(m[2] or 0)) if m else (1, 0)


class ShardError(RuntimeError):
    """A shard or manifest that is missing, corrupt or does not follow the schema."""


# what h5py raises for a file whose metadata (superblock, object headers, B-trees, heaps) does
# not parse, or whose chunk fails its checksum: never shown as such, always as a ShardError
H5_ERRORS: tuple[type[BaseException], ...] = (
    OSError,
    KeyError,
    ValueError,
    RuntimeError,
    TypeError,
    IndexError,
    AttributeError,
    UnicodeDecodeError,
    OverflowError,
)


def _hash_value(h, value) -> None:
    """Feed ``value`` (an attribute's or a dataset's decoded content) to hash ``h``,
    unambiguously: type, dtype, shape and bytes; strings as UTF-8 with their length."""
    if isinstance(value, str):
        b = value.encode("utf-8", "surrogateescape")
        h.update(b"s%d:" % len(b) + b)
    elif isinstance(value, bytes):
        h.update(b"b%d:" % len(value) + value)
    else:
        a = np.asarray(value)
        if a.dtype.kind == "O":
            h.update(b"o%d:" % a.size)
            for x in a.reshape(-1):
                _hash_value(h, x)
        else:
            names = repr(a.dtype.descr) if a.dtype.names else ""
            h.update(f"a{a.dtype.str}{names}{a.shape}:".encode())
            h.update(np.ascontiguousarray(a).tobytes())


def _chunk_table(ds: h5py.Dataset) -> list[tuple[tuple[int, ...], int, int, int]]:
    """(chunk offset, filter mask, stored size, file address) of every stored chunk of ``ds``,
    in chunk-offset order (walks the dataset's chunk B-tree)."""
    rows: list[tuple[tuple[int, ...], int, int, int]] = []
    if hasattr(ds.id, "chunk_iter"):
        ds.id.chunk_iter(
            lambda c: rows.append(
                (tuple(int(x) for x in c.chunk_offset), c.filter_mask, c.size, c.byte_offset)
            )
        )
    else:  # pragma: no cover  (HDF5 before 1.14)
        for i in range(ds.id.get_num_chunks()):
            c = ds.id.get_chunk_info(i)
            rows.append(
                (tuple(int(x) for x in c.chunk_offset), c.filter_mask, c.size, c.byte_offset)
            )
    return sorted(rows)


def _dataset_digest(ds: h5py.Dataset, raw: int) -> str:
    """SHA-256 of one dataset: dtype, shape, chunking, filters and content (decoded; for the
    :data:`BULK` datasets each chunk's place, size, filter mask and stored Fletcher-32 value,
    read from the file descriptor ``raw``)."""
    h = hashlib.sha256()
    names = repr(ds.dtype.descr) if ds.dtype.names else ""
    h.update(f"{ds.dtype.str}{names}|{ds.shape}|{ds.chunks}".encode())
    dcpl = ds.id.get_create_plist()
    for i in range(dcpl.get_nfilters()):
        code, flags, values, _ = dcpl.get_filter(i)
        h.update(f"|f{code},{flags},{tuple(values)}".encode())
    if ds.name.lstrip("/") in BULK and ds.chunks and ds.fletcher32:
        chunks = _chunk_table(ds)
        h.update(b"|n%d" % len(chunks))
        for offset, mask, size, address in chunks:
            tail = os.pread(raw, 4, address + size - 4) if size >= 4 else b""
            h.update(f"|c{offset},{mask},{size}:".encode() + tail)
    else:
        _hash_value(h, ds[()])
    return h.hexdigest()


def content_digests(f: h5py.File, path: str | os.PathLike) -> dict[str, str]:
    """One SHA-256 per attribute (``attribute NAME``) and per dataset (``dataset NAME``) of the
    open shard ``f`` at ``path``, the digest's own two attributes left out. Reading it parses
    every piece of the file's metadata (object headers, B-trees, heaps) and decodes every
    dataset but the image-sized ones (:data:`BULK`). ShardError naming the dataset whose
    chunks fail their checksum; other h5py errors (unparseable metadata) propagate."""
    table: dict[str, str] = {}
    for name in sorted(f.attrs):
        if name in (DIGEST_ATTR, DIGEST_TABLE_ATTR):
            continue
        h = hashlib.sha256()
        _hash_value(h, f.attrs[name])
        table[f"attribute {name}"] = h.hexdigest()
    raw = os.open(path, os.O_RDONLY)
    try:
        for name in sorted(f):
            obj = f[name]
            if not isinstance(obj, h5py.Dataset):
                table[f"object {name}"] = type(obj).__name__
                continue
            try:
                table[f"dataset {name}"] = _dataset_digest(obj, raw)
            except OSError as e:
                raise ShardError(
                    f"{path}: '{name}' is corrupt: a chunk fails its checksum or does not "
                    f"decode ({describe_h5(e)})"
                ) from e
    finally:
        os.close(raw)
    return table


def table_digest(table: dict[str, str]) -> str:
    """``content_sha256``: the SHA-256 of a :func:`content_digests` table's JSON text."""
    return hashlib.sha256(_table_text(table).encode()).hexdigest()


def _table_text(table: dict[str, str]) -> str:
    return json.dumps(table, sort_keys=True, separators=(",", ":"))


def seal(f: h5py.File, path: str | os.PathLike) -> str:
    """Store the content digest of the shard ``f`` (open for writing, at ``path``) in its
    attributes; returns ``content_sha256``. The writer's last step; a tool that edits a shard
    on purpose calls it again."""
    f.flush()
    table = content_digests(f, path)
    f.attrs[DIGEST_TABLE_ATTR] = _table_text(table)
    f.attrs[DIGEST_ATTR] = table_digest(table)
    return table_digest(table)


def seal_file(path: str | os.PathLike, update_manifest: bool = True) -> str:
    """:func:`seal` a shard file on disk, for tools (and tests) that edit a shard on purpose,
    and write its whole-file checksum again (:func:`write_file_checksum`; a shard older than
    format 1.3 has none); ``update_manifest``: also bring the entry of the ``manifest.json``
    beside it that lists it up to date (its SHA-256, size and content digest; written
    atomically)."""
    path = Path(path)
    with h5py.File(path, "r+") as f:
        digest = seal(f, path)
        userblock = f.userblock_size
        fmt = _text_attr(f.attrs.get("format_version")) or FORMAT_VERSION
    if userblock:
        write_file_checksum(path, fmt)
    manifest = path.parent / MANIFEST
    if update_manifest and manifest.is_file():
        doc = json.loads(manifest.read_text())
        for e in doc.get("shards", []):
            if e.get("file") == path.name:
                e.update(sha256=sha256_file(path), bytes=path.stat().st_size)
                e[DIGEST_ATTR] = digest
        atomic_write_text(manifest, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return digest


def _header_fields(fmt: str, covered: int) -> bytes:
    """The first :data:`_HEAD_FIELDS` bytes of a checksum header (see :data:`USERBLOCK`)."""
    text = fmt.encode("ascii")
    if len(text) > 8:
        raise ValueError(f"format version {fmt!r} does not fit the checksum header")
    return (
        FILE_MAGIC
        + text.ljust(8, b"\0")
        + b"sha256".ljust(8, b"\0")
        + covered.to_bytes(8, "little")
    )


def _body_digest(fh, fields: bytes, block: int = 1 << 22) -> tuple[bytes, int]:
    """(SHA-256 of ``fields`` and every byte of the open file ``fh`` after the userblock, the
    number of those bytes)."""
    h = hashlib.sha256(fields)
    fh.seek(USERBLOCK)
    buf = bytearray(block)
    view = memoryview(buf)
    n = 0
    while k := fh.readinto(buf):
        h.update(view[:k])
        n += k
    return h.digest(), n


def write_file_checksum(path: str | os.PathLike, fmt: str = FORMAT_VERSION) -> None:
    """Write the whole-file checksum header into the userblock of the shard file at ``path``,
    closed by HDF5 (the writer's step between closing the file and renaming it into place;
    :func:`seal_file` after an edit). ValueError for a file without the userblock."""
    with open(path, "r+b") as fh:
        head = fh.read(USERBLOCK + len(HDF5_SIGNATURE))
        if head[USERBLOCK:] != HDF5_SIGNATURE:
            raise ValueError(f"{path}: no {USERBLOCK}-byte userblock before its HDF5 superblock")
        covered = os.fstat(fh.fileno()).st_size - USERBLOCK
        fields = _header_fields(fmt, covered)
        digest, _ = _body_digest(fh, fields)
        fh.seek(0)
        fh.write((fields + digest).ljust(USERBLOCK, b"\0"))


# resolved path -> (device, inode, size, mtime, ctime) of a file whose checksum held, in this
# process (and in DataLoader workers, handed over with a ShardSet): a file is hashed once per
# process while it stays as it was. A file changed within the last _RACY_S seconds is not
# remembered: a change in the same timestamp tick would keep its stat.
_CHECKED: dict[str, tuple[int, ...]] = {}
_RACY_S = 2.0


def _stat_key(st: os.stat_result) -> tuple[int, ...]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def check_file_checksum(path: str | os.PathLike, fmt: str | None = None) -> bool:
    """Check the whole-file checksum of the shard at ``path`` (format 1.3 on): True when it
    holds, False for a file without one (its HDF5 superblock at byte 0: a shard older than
    format 1.3). ShardError naming ``path`` for bytes that differ from the checksum they were
    written with, a damaged header (every byte of the userblock is checked) or, given ``fmt``
    (the file's ``format_version``), a header of another format. Remembered per process
    (:data:`_CHECKED`) while the file's stat stays the same."""
    path = Path(path)
    key = str(path.resolve())
    with open(path, "rb") as fh:
        before = _stat_key(os.fstat(fh.fileno()))
        if _CHECKED.get(key) == before:
            return True
        head = fh.read(USERBLOCK + len(HDF5_SIGNATURE))
        if head[: len(HDF5_SIGNATURE)] == HDF5_SIGNATURE:
            return False
        redo = f"the file changed or is corrupt; {REDO}"
        if head[USERBLOCK:] != HDF5_SIGNATURE and head[: len(FILE_MAGIC)] != FILE_MAGIC:
            raise ShardError(
                f"{path}: neither a shard's checksum header nor HDF5 at its start: {redo}"
            )
        fields, stored = head[:_HEAD_FIELDS], head[_HEAD_FIELDS:_HEAD]
        covered = int.from_bytes(fields[32:40], "little")
        written = fields[16:24].rstrip(b"\0").decode("ascii", "replace")
        if (
            fields[:16] != FILE_MAGIC
            or fields[24:32] != b"sha256".ljust(8, b"\0")
            or any(head[_HEAD:USERBLOCK])
        ):
            raise ShardError(
                f"{path}: its checksum header (the first {USERBLOCK} bytes) is damaged: {redo}"
            )
        digest, n = _body_digest(fh, fields)
        after = os.fstat(fh.fileno())
    if n != covered:
        raise ShardError(
            f"{path}: holds {n} bytes after its checksum header, written with {covered} "
            f"(truncated, extended or damaged): {redo}"
        )
    if digest != stored:
        # where, when it is inside a chunk: read every chunk (the failure path only)
        rows = [p.removeprefix(f"{path}: ") for p in check_chunks(path) if "' rows " in p]
        where = f": {rows[0]}" if rows else ""
        raise ShardError(
            f"{path}: its bytes differ from the checksum it was written with{where}: {redo}"
        )
    if fmt is not None and written != fmt:
        raise ShardError(
            f"{path}: its checksum header says format {written}, its attributes {fmt}: {redo}"
        )
    if _stat_key(after) == before and time.time() - after.st_mtime > _RACY_S:
        _CHECKED[key] = before
    return True


def _check_file_checksum(f: h5py.File, path: Path) -> None:
    """The whole-file checksum of the open shard ``f`` (:func:`check_file_checksum`), required
    from format 1.3; a shard older than that has none and is checked as before."""
    fmt = _text_attr(f.attrs.get("format_version"))
    ub = f.userblock_size
    if ub == 0 and _version_tuple(fmt) < CHECKSUM_SINCE:
        return
    if ub != USERBLOCK or not check_file_checksum(path, fmt):
        what = "none" if ub == 0 else f"a userblock of {ub} bytes"
        raise ShardError(
            f"{path}: lacks its whole-file checksum ({what}), which every shard of format "
            f"{'.'.join(map(str, CHECKSUM_SINCE))} on carries: the file is damaged; {REDO}"
        )


def _text_attr(value) -> str | None:
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def check_digest(f: h5py.File, path: str | os.PathLike, listed: bool = False) -> None:
    """Check the content digest of the open shard ``f``; ShardError naming ``path`` and what
    differs (the attributes and datasets whose digest changed), or a shard of format 1.2 on
    without its digest (or ``listed`` with a digest in its manifest). A shard older than
    format 1.2 carries no digest: only its chunk checksums protect it."""
    stored = _text_attr(f.attrs.get(DIGEST_ATTR))
    text = _text_attr(f.attrs.get(DIGEST_TABLE_ATTR))
    table = content_digests(f, path)  # parses every piece of metadata, whatever the version
    if stored is None or text is None:
        if _version_tuple(f.attrs.get("format_version")) >= DIGEST_SINCE or listed:
            raise ShardError(
                f"{path}: lacks its content digest ({DIGEST_ATTR}), which every shard of format "
                f"{FORMAT_VERSION} carries: the file is damaged; {REDO}"
            )
        return
    redo = f"the file changed or is corrupt; {REDO}"
    if hashlib.sha256(text.encode()).hexdigest() != stored:
        raise ShardError(f"{path}: its content digest table is damaged: {redo}")
    try:
        written = json.loads(text)
    except ValueError:
        raise ShardError(f"{path}: its content digest table is damaged: {redo}") from None
    if not isinstance(written, dict):
        raise ShardError(f"{path}: its content digest table is damaged: {redo}")
    differ = [k for k in sorted(set(written) | set(table)) if written.get(k) != table.get(k)]
    if differ:
        what = ", ".join(
            k if k in table and k in written else f"{k} ({'missing' if k in written else 'added'})"
            for k in differ[:6]
        )
        more = f" and {len(differ) - 6} more" if len(differ) > 6 else ""
        raise ShardError(
            f"{path}: content digest mismatch in {what}{more}, not what was written: {redo}"
        )


def _check_listed_digest(f: h5py.File, path: Path, entry: dict | None) -> None:
    """ShardError unless the shard's ``content_sha256`` is the one its manifest ``entry``
    lists (when it lists one)."""
    expected = None if entry is None else entry.get(DIGEST_ATTR)
    stored = _text_attr(f.attrs.get(DIGEST_ATTR))
    if expected is not None and expected != stored:
        raise ShardError(
            f"{path}: its content digest {str(stored)[:12]}... is not the {expected[:12]}... the "
            "manifest lists for it (another shard's file, or changed since)"
        )


def shard_identity(f: h5py.File) -> dict:
    """What a shard says it is: split, shard_index and frame_range (None where a shard written
    before they were recorded lacks them), n_clean, n_degraded."""
    fr = f.attrs.get("frame_range")
    idx = f.attrs.get("shard_index")
    return {
        "split": _text_attr(f.attrs.get("split")),
        "shard_index": None if idx is None else int(idx),
        "frame_range": None if fr is None else [int(x) for x in np.asarray(fr).reshape(-1)],
        "n_clean": int(f["clean"].shape[0]),
        "n_degraded": int(f["degraded"].shape[0]),
    }


def _describe_identity(d: dict) -> str:
    parts = [f"split {d.get('split')!r}"]
    if d.get("shard_index") is not None:
        parts.append(f"shard {d['shard_index']}")
    fr = d.get("frame_range")
    if fr is not None:
        parts.append(f"(frames {fr[0]}..{fr[1] - 1})")
    return " ".join(parts)


def identity_problems(
    path: Path,
    ident: dict,
    entry: dict | None = None,
    config: str | None = None,
    manifest_config: dict | None = None,
) -> list[str]:
    """Why the shard at ``path`` that says it is ``ident`` (:func:`shard_identity`) is not the
    shard its file name, its manifest ``entry`` and the manifest's configuration
    (``manifest_config``; ``config``: the shard's own ``config`` attribute) say it is."""
    problems = []
    m = _SHARD_NAME.fullmatch(path.name)
    if m is not None:
        named = {"split": m[1], "shard_index": int(m[2])}
        if ident["split"] != named["split"] or (
            ident["shard_index"] is not None and ident["shard_index"] != named["shard_index"]
        ):
            problems.append(
                f"{path}: holds {_describe_identity(ident)}, but its name says "
                f"{_describe_identity(named)} (renamed or copied from another shard's file?)"
            )
    if entry is not None:
        wrong = []
        for key in ("split", "shard_index", "frame_range", "n_clean", "n_degraded"):
            listed = entry.get(key)
            if listed is None or ident.get(key) is None:
                continue
            if (list(listed) if key == "frame_range" else listed) != ident[key]:
                wrong.append(key)
        if wrong:
            listed = _describe_identity(entry)
            counts = f", {entry.get('n_clean')} clean / {entry.get('n_degraded')} degraded"
            has = f", {ident['n_clean']} clean / {ident['n_degraded']} degraded"
            problems.append(
                f"{path}: holds {_describe_identity(ident)}{has}, but the manifest lists it as "
                f"{listed}{counts} ({', '.join(wrong)} differ)"
            )
    if manifest_config is not None and config is not None:
        try:
            own = json.loads(config)
        except ValueError:
            own = None
        if own != manifest_config:
            diff = (
                _config_difference(own, manifest_config) if isinstance(own, dict) else "unparseable"
            )
            problems.append(
                f"{path}: written with another configuration than the manifest's ({diff})"
            )
    return problems


def check_format(value, where: str | os.PathLike) -> None:
    """Raise ShardError naming ``where`` unless ``value`` (a ``format_version``: ``"1.0"``, or
    the int 1 of manifests written before the minor number; None = a shard written before
    shards carried one) is of major version :data:`FORMAT_MAJOR`."""
    if value is None:
        return
    text = value.decode() if isinstance(value, bytes) else str(value)
    m = re.fullmatch(r"(\d+)(?:\.\d+)?", text.strip())
    if m is None or int(m[1]) != FORMAT_MAJOR:
        raise ShardError(
            f"{where}: format version {text} is not one this weathergen reads "
            f"({FORMAT_MAJOR}.x); read it with the weathergen that wrote it, or synthesise it again"
        )


def check_entries(path: Path, entries) -> None:
    """ShardError naming manifest ``path`` and the entry for a shard entry that lacks a key of
    :data:`ENTRY_KEYS` (or has the wrong type) or whose file leaves the folder."""
    if not isinstance(entries, list):
        raise ShardError(f"{path}: malformed manifest ('shards' is not a list)")
    for k, e in enumerate(entries):
        if not isinstance(e, dict):
            raise ShardError(f"{path}: shard entry {k} is not an object")
        where = f"{path}: shard entry {k} ({e.get('file')!r})"
        missing = [key for key in ENTRY_KEYS if key not in e]
        if missing:
            raise ShardError(f"{where} lacks {', '.join(missing)}")
        wrong = [key for key, t in ENTRY_KEYS.items() if not isinstance(e[key], t)]
        if wrong:
            raise ShardError(f"{where}: {', '.join(wrong)} of the wrong type")
        if leaves_folder(e["file"]):
            raise ShardError(f"{where}: the file leaves the folder {path.parent}")


def compression_options(name: str) -> dict:
    """h5py ``create_dataset`` keywords for a lossless compression by name.

    Chosen by measurement (benchmarks/bench_shards.py): Zstd level 1 (hdf5plugin) compresses
    natural images ~1.25x at ~300 MB/s, LZ4 ~1.08x at ~750 MB/s, gzip-1 ~1.35x at only ~45 MB/s.
    """
    if name == "zstd":
        return dict(hdf5plugin.Zstd(clevel=1))
    if name == "lz4":
        return dict(hdf5plugin.LZ4())
    if name == "gzip":
        return {"compression": "gzip", "compression_opts": 1}
    if name == "none":
        return {}
    raise ValueError(f"unknown compression {name!r}; choose from {COMPRESSIONS}")


class ShardWriter:
    """Write one shard under a temporary name; :meth:`close` renames it into place.

    Images are appended frame by frame so memory stays flat (the small datasets' rows wait for a
    whole chunk, less than a chunk of each kept: :meth:`_stage`); an exception (or a kill) leaves
    only the temporary file, which the next run deletes.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        size: tuple[int, int],
        attrs: dict,
        lanes_shape: tuple[int, int] | None = None,
        with_depth_gt: bool = False,
        compression: str = "zstd",
        with_boxes: bool = False,
        with_sequences: bool = False,
    ):
        self.path = Path(path)
        self.tmp = temp_path(self.path)
        self.format_version = FORMAT_VERSION
        # the userblock that will hold the whole-file checksum (none before format 1.3)
        userblock = USERBLOCK if _version_tuple(FORMAT_VERSION) >= CHECKSUM_SINCE else 0
        self.f = h5py.File(
            self.tmp,
            "w",
            libver="earliest",
            track_order=False,
            userblock_size=userblock,
            rdcc_nbytes=WRITE_CHUNK_CACHE,
        )
        self._fd: int | None = self.f.id.get_vfd_handle()  # None once closed cleanly
        try:
            with space_errors(self.path):
                self._create(
                    size, attrs, lanes_shape, with_depth_gt, compression, with_boxes, with_sequences
                )
        except BaseException:
            self.abort()
            raise
        # One handle per dataset for the writer's whole life, each flushed right after its
        # append: HDF5 allocates a chunk's file space when the chunk leaves the cache, so the
        # layout (and the bytes) must not depend on when Python happens to drop a transient
        # handle (a sampling profiler such as a Dask worker's holds frames, and their locals,
        # for a while).
        self._ds = {name: self.f[name] for name in self.f}
        # The rows of the small datasets (all but BULK) wait here until a chunk's worth has
        # come (:meth:`_stage`) and are written together; the rest at :meth:`close`.
        self._rows: dict[str, list[np.ndarray]] = {n: [] for n in self._ds if n not in BULK}
        self.n_clean = 0
        self.n_degraded = 0

    def _create(
        self,
        size: tuple[int, int],
        attrs: dict,
        lanes_shape: tuple[int, int] | None,
        with_depth_gt: bool,
        compression: str,
        with_boxes: bool,
        with_sequences: bool = False,
    ) -> None:
        w, h = size
        # every numeric dataset's chunks carry a checksum (CHECKSUM); ``source`` holds
        # variable-length strings, which HDF5 filters cannot take
        codec = compression_options(compression)
        comp = {**codec, **CHECKSUM}
        img = dict(shape=(0, h, w, 3), maxshape=(None, h, w, 3), chunks=(1, h, w, 3), dtype="u1")
        plane = dict(shape=(0, h, w), maxshape=(None, h, w), chunks=(1, h, w), dtype="<f4")
        f = self.f
        f.create_dataset("clean", **img, **comp, track_times=False)
        f.create_dataset("degraded", **img, **comp, track_times=False)
        # Byte shuffle before the codec: dense float depth compresses 3.5x instead of 2.2x.
        f.create_dataset("depth", **plane, **comp, shuffle=bool(codec), track_times=False)
        if with_depth_gt:
            f.create_dataset("depth_gt", **plane, **comp, track_times=False)
        if lanes_shape is not None:
            n_l, n_r = lanes_shape
            f.create_dataset(
                "lanes",
                shape=(0, n_l, n_r),
                maxshape=(None, n_l, n_r),
                dtype="<i4",
                chunks=(64, n_l, n_r),
                track_times=False,
                **CHECKSUM,
            )
            f.create_dataset(
                "h_samples",
                shape=(0, n_r),
                maxshape=(None, n_r),
                dtype="<i4",
                chunks=(64, n_r),
                track_times=False,
                **CHECKSUM,
            )
        small = dict(maxshape=(None,), chunks=(256,), track_times=False)
        if with_boxes:
            f.create_dataset("boxes", shape=(0,), dtype=BOX_DTYPE, **small, **CHECKSUM)
        f.create_dataset("clean_index", shape=(0,), dtype="<i8", **small, **CHECKSUM)
        f.create_dataset("params", shape=(0,), dtype=PARAMS_DTYPE, **small, **CHECKSUM)
        f.create_dataset("frame_index", shape=(0,), dtype="<i8", **small, **CHECKSUM)
        f.create_dataset("frame_seed", shape=(0,), dtype="<u8", **small, **CHECKSUM)
        f.create_dataset("source", shape=(0,), dtype=h5py.string_dtype(), **small)
        f.create_dataset("depth_record", shape=(0,), dtype=DEPTH_RECORD_DTYPE, **small, **CHECKSUM)
        f.create_dataset(
            "intrinsics",
            shape=(0, 4),
            maxshape=(None, 4),
            dtype="<f8",
            chunks=(256, 4),
            track_times=False,
            **CHECKSUM,
        )
        if with_sequences:
            text = f"S{SEQUENCE_ID_BYTES}"
            f.create_dataset("sequence_id", shape=(0,), dtype=text, **small, **CHECKSUM)
            f.create_dataset("sequence", shape=(0,), dtype=SEQUENCE_DTYPE, **small, **CHECKSUM)
        for k, v in attrs.items():
            f.attrs[k] = v
        f.attrs["format_version"] = self.format_version

    def _append(self, ds: h5py.Dataset, rows: Sequence[np.ndarray] | np.ndarray) -> None:
        """Write ``rows`` after the rows of ``ds`` and flush them to the file: an array in one
        write, a list of arrays (images) one write each, which spares copying them into one."""
        if not len(rows):
            return
        n = ds.shape[0]
        with space_errors(self.path):
            ds.resize(n + len(rows), axis=0)
            if isinstance(rows, np.ndarray):
                ds[n:] = rows
            else:
                for k, row in enumerate(rows):
                    ds[n + k] = row
            ds.id.flush()

    def _check_shapes(self, clean, depth, degraded, params) -> None:
        """ValueError naming the shard unless the frame's images and depth have the shard's
        frame size and there is one parameter row per degraded image (checked before any
        write: the images go in one by one, so a bad one found late would leave a part)."""
        image = self._ds["clean"].shape[1:]
        named = [("clean image", clean), ("depth", depth)]
        named += [(f"degraded image {k}", d) for k, d in enumerate(degraded)]
        for name, value in named:
            want = image[:2] if name == "depth" else image
            if np.shape(value) != want:
                raise ValueError(f"{self.path}: {name} is {np.shape(value)}, the shard's {want}")
        if len(params) != len(degraded):
            raise ValueError(
                f"{self.path}: {len(params)} parameter rows for {len(degraded)} degraded images"
            )

    def _stage(self, name: str, value: np.ndarray) -> None:
        """Keep ``value`` (rows of the small dataset ``name``) until they fill a chunk, then
        append the whole chunks in one write and keep the rest: one HDF5 write per chunk
        instead of one per frame, and no chunk written twice (:meth:`close` writes the rest)."""
        rows = self._rows[name]
        rows.append(value)
        chunk = self._ds[name].chunks[0]
        if sum(len(r) for r in rows) >= chunk:
            staged = np.concatenate(rows)
            whole = len(staged) - len(staged) % chunk
            self._append(self._ds[name], staged[:whole])
            rows[:] = [staged[whole:]]

    def add_frame(
        self,
        clean: np.ndarray,
        depth: np.ndarray,
        intrinsics: tuple[float, float, float, float],
        source: str,
        frame_index: int,
        frame_seed: int,
        degraded: list[np.ndarray],
        params: np.ndarray,
        depth_gt: np.ndarray | None = None,
        lanes: np.ndarray | None = None,
        h_samples: np.ndarray | None = None,
        boxes: np.ndarray | None = None,
        depth_record: dict | None = None,
        sequence: tuple[str, np.ndarray] | None = None,
    ) -> None:
        """Append one clean frame and its degraded variants (params: one row per variant;
        boxes: BOX_DTYPE rows of its objects, possibly none; depth_record: where its depth came
        from, the ``Frame.extra`` keys of :data:`DEPTH_RECORD_DTYPE`, None = unknown;
        sequence: (sequence id, one ``SEQUENCE_DTYPE`` row per variant), required by and only
        taken by a writer ``with_sequences``)."""
        f = self._ds
        ci = self.n_clean
        if ("sequence" in f) != (sequence is not None):
            raise ValueError(
                f"{self.path}: this shard "
                + (
                    "stores sequences; the frame has none"
                    if sequence is None
                    else "has no sequences"
                )
            )
        seq_id = b""
        if sequence is not None:
            seq_id = sequence[0].encode("utf-8", "surrogateescape")
            if len(seq_id) > SEQUENCE_ID_BYTES:
                raise ValueError(
                    f"{self.path}: sequence id {sequence[0]!r} is longer than "
                    f"{SEQUENCE_ID_BYTES} bytes"
                )
            if len(sequence[1]) != len(degraded):
                raise ValueError(f"{self.path}: one sequence row per degraded image expected")
        record = depth_record_row(depth_record or {}, f"{self.path}: {source}")
        self._check_shapes(clean, depth, degraded, params)
        self._append(f["clean"], [clean])
        self._append(f["depth"], [np.asarray(depth, np.float32)])
        self._stage("intrinsics", np.asarray(intrinsics, np.float64)[None])
        self._stage("source", np.array([source], dtype=object))
        self._stage("depth_record", record)
        self._stage("frame_index", np.array([frame_index], np.int64))
        self._stage("frame_seed", np.array([frame_seed], np.uint64))
        if "depth_gt" in f:
            if depth_gt is None:
                raise ValueError(f"{self.path}: this shard stores depth_gt; the frame has none")
            self._append(f["depth_gt"], [np.asarray(depth_gt, np.float32)])
        if "lanes" in f:
            if lanes is None or h_samples is None:
                raise ValueError(f"{self.path}: this shard stores lanes; the frame has none")
            self._stage("lanes", lanes[None].astype(np.int32))
            self._stage("h_samples", h_samples[None].astype(np.int32))
        if "boxes" in f:
            if boxes is None:
                raise ValueError(f"{self.path}: this shard stores boxes; the frame has none")
            if len(boxes):
                objects = np.asarray(boxes, BOX_DTYPE).copy()
                objects["clean_index"] = ci
                self._stage("boxes", objects)
        rows = np.asarray(params, PARAMS_DTYPE).copy()
        rows["clean_index"] = ci
        self._append(f["degraded"], degraded)
        self._stage("clean_index", np.full(len(degraded), ci, np.int64))
        self._stage("params", rows)
        if sequence is not None:
            self._stage("sequence_id", np.array([seq_id], f"S{SEQUENCE_ID_BYTES}"))
            self._stage("sequence", np.asarray(sequence[1], SEQUENCE_DTYPE))
        self.n_clean += 1
        self.n_degraded += len(degraded)

    def add(
        self,
        frame,
        frame_index: int,
        frame_seed: int,
        degraded,
        params,
        sequence: tuple[str, np.ndarray] | None = None,
    ) -> None:
        """:meth:`add_frame` for a dataset :class:`~weathergen.datasets.base.Frame`."""
        c = frame.camera
        self.add_frame(
            frame.image,
            frame.depth,
            (c.fx, c.fy, c.cx, c.cy),
            frame.source,
            frame_index,
            frame_seed,
            degraded,
            params,
            depth_gt=frame.depth_gt,
            lanes=frame.lanes,
            h_samples=frame.h_samples,
            boxes=frame.boxes,
            depth_record=frame.extra,
            sequence=sequence,
        )

    def close(
        self, skipped: list[dict] | None = None, guard: Callable[[Path], None] | None = None
    ) -> None:
        """Finish the file, seal it with its content digest (:func:`seal`), close it, write its
        whole-file checksum (:func:`write_file_checksum`) and atomically move it to its final
        name. ``guard(path)``: called just before the rename; it raises to
        stop it (a pool worker whose run is gone must not put a shard into the folder)."""
        with space_errors(self.path):
            for name, rows in self._rows.items():
                self._append(self._ds[name], np.concatenate(rows) if rows else rows)
            self.f.attrs["skipped"] = json.dumps(skipped or [])
            seal(self.f, self.tmp)
            userblock = self.f.userblock_size
            self.f.close()
            self._fd = None
            if userblock:
                write_file_checksum(self.tmp, self.format_version)
            with open(self.tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            if guard is not None:
                guard(self.path)
            os.replace(self.tmp, self.path)

    def abort(self) -> None:
        """Drop the temporary file (after any failure, a failed write included).

        HDF5 cannot close a file whose last write failed (a full disk): it retries the flush, and
        a handle left open crashes the interpreter at exit. So the file's descriptor is first
        pointed at ``/dev/null``, where the flush succeeds, and the file is closed and deleted.
        """
        if self._fd is not None:
            null = os.open(os.devnull, os.O_RDWR)
            try:
                os.dup2(null, self._fd)
            finally:
                os.close(null)
            self._fd = None
            with contextlib.suppress(Exception):  # the error that brought us here goes on
                self.f.close()
        self.tmp.unlink(missing_ok=True)


@dataclass(frozen=True)
class ShardInfo:
    """One manifest entry."""

    file: str
    split: str
    n_clean: int
    n_degraded: int
    sha256: str
    bytes: int
    # what the shard says it is (checked against the file when it is opened); None in the
    # entries of manifests written before format 1.2
    shard_index: int | None = None
    frame_range: list[int] | None = None
    content_sha256: str | None = None


def shard_info(path: Path, sha256: str | None = None) -> tuple[ShardInfo, list[dict]]:
    """Counts, checksums, identity and skipped frames of a finished shard file; ``sha256``:
    the file's SHA-256 where the caller has just computed it (a rerun checking a kept shard
    against its manifest), so the file is not read through again."""
    with h5py.File(path, "r") as f:
        ident = shard_identity(f)
        info = ShardInfo(
            file=path.name,
            split=str(ident["split"]),
            n_clean=ident["n_clean"],
            n_degraded=ident["n_degraded"],
            sha256=sha256 or sha256_file(path),
            bytes=path.stat().st_size,
            shard_index=ident["shard_index"],
            frame_range=ident["frame_range"],
            content_sha256=_text_attr(f.attrs.get(DIGEST_ATTR)),
        )
        skipped = json.loads(f.attrs.get("skipped", "[]"))
    return info, skipped


def write_manifest(directory: str | os.PathLike, shards: list[ShardInfo], meta: dict) -> Path:
    """Write ``manifest.json`` atomically (the last step of a run)."""
    directory = Path(directory)
    doc = dict(meta)
    doc["format_version"] = FORMAT_VERSION
    doc["shards"] = [s.__dict__ for s in shards]
    doc["totals"] = {
        "shards": len(shards),
        "clean": sum(s.n_clean for s in shards),
        "degraded": sum(s.n_degraded for s in shards),
    }
    path = directory / MANIFEST
    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def read_manifest(directory: str | os.PathLike) -> dict:
    """Parse ``manifest.json``; raise ShardError naming the file when missing or malformed."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        if path.parent.is_dir() and any(path.parent.glob(PART_GLOB)):
            raise ShardError(
                f"{path}: no manifest, but part manifests of an array job are here; join them "
                f"with `weathergen merge {path.parent}`"
            )
        raise ShardError(f"{path}: no manifest (the synthesis did not finish, or wrong folder)")
    try:
        doc = json.loads(path.read_text())
        doc["shards"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ShardError(f"{path}: malformed manifest ({e})") from e
    check_format(doc.get("format_version"), path)
    check_entries(path, doc["shards"])
    return doc


def part_manifest_name(index: int, count: int) -> str:
    """File name of the manifest of part ``index`` of ``count``."""
    return f"manifest-part-{index}-of-{count}.json"


def write_part_manifest(
    directory: str | os.PathLike,
    index: int,
    count: int,
    planned: list[tuple[str, str, int, int]],
    tasks: list[str],
    shards: list[ShardInfo],
    skipped_by_task: dict[str, list[dict]],
    meta: dict,
) -> Path:
    """Write part ``index`` of ``count``'s manifest atomically (the last step of a part's run).

    ``planned``: (file, split, start, stop) of every shard of the whole run, in plan order;
    ``tasks``: the files this part was responsible for; ``shards``: those it wrote (a task whose
    frames were all skipped writes none); ``skipped_by_task``: skipped frames per task.
    """
    directory = Path(directory)
    doc = dict(meta)
    doc["format_version"] = FORMAT_VERSION
    doc["part"] = {"index": index, "count": count, "rule": "planned shard k -> part k % count"}
    doc["planned"] = [list(p) for p in planned]
    doc["tasks"] = list(tasks)
    doc["shards"] = [s.__dict__ for s in shards]
    doc["skipped_by_task"] = skipped_by_task
    doc["totals"] = {
        "shards": len(shards),
        "clean": sum(s.n_clean for s in shards),
        "degraded": sum(s.n_degraded for s in shards),
    }
    path = directory / part_manifest_name(index, count)
    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def find_parts(directories: Sequence[str | os.PathLike]) -> list[tuple[Path, dict]]:
    """Every part manifest in ``directories``: (path, parsed document), sorted by part index."""
    found = []
    seen = set()
    for d in directories:
        d = Path(d)
        if not d.is_dir():
            raise ShardError(f"{d}: not a folder")
        if d.resolve() in seen:
            continue
        seen.add(d.resolve())
        for path in sorted(d.glob(PART_GLOB)):
            m = _PART_RE.fullmatch(path.name)
            if m is None:
                continue
            try:
                doc = json.loads(path.read_text())
                part = doc["part"]
                ok = (int(part["index"]), int(part["count"])) == (int(m[1]), int(m[2]))
                doc["planned"], doc["tasks"], doc["shards"], doc["config"]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise ShardError(f"{path}: malformed part manifest ({e})") from e
            if not ok:
                raise ShardError(f"{path}: names part {m[1]} of {m[2]} but says {part}")
            check_format(doc.get("format_version"), path)
            check_entries(path, doc["shards"])
            names = [("planned shard", str(p[0])) for p in doc["planned"]]
            names += [("task", str(t)) for t in doc["tasks"]]
            for what, name in names:
                if leaves_folder(name):
                    raise ShardError(f"{path}: {what} {name!r} leaves the folder of the shards")
            found.append((path, doc))
    found.sort(key=lambda pd: pd[1]["part"]["index"])  # stable: folders in the order given
    return found


def _config_difference(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b), key=str)
    diff = [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]
    return "; ".join(diff)


def _transfer(src: Path, dst: Path, mode: str) -> None:
    """Put ``src`` at ``dst`` (copy, hard link falling back to copy, or move), atomically."""
    tmp = temp_path(dst)
    tmp.unlink(missing_ok=True)
    try:
        with space_errors(dst):
            if mode == "move":
                shutil.move(src, tmp)
            elif mode == "link":
                try:
                    os.link(src, tmp)
                except OSError:
                    shutil.copyfile(src, tmp)
            elif mode == "copy":
                shutil.copyfile(src, tmp)
            else:
                raise ValueError(f"unknown merge mode {mode!r}; choose copy, link or move")
            os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


MERGE_MODES = ("copy", "link", "move")


def merge(
    directories: list[str | os.PathLike],
    out: str | os.PathLike | None = None,
    mode: str = "copy",
    checksums: bool = True,
) -> Path:
    """Join the parts of an array job into one shard folder with one ``manifest.json``.

    ``directories`` hold the part manifests (all parts may share one folder); ``out`` defaults
    to the only directory given. Checks, naming the files involved: every part of ``1..N`` is
    there exactly once, all parts share one configuration, version and plan, every planned
    shard belongs to exactly one part, every listed shard file exists with its size (and, with
    ``checksums``, its SHA-256). Shard files from other folders are copied, hard-linked or
    moved (``mode``) into ``out``; the manifest is written last. The result equals the folder a
    single run would have written: same shard bytes, same ``manifest.json``.
    """
    if mode not in MERGE_MODES:
        raise ValueError(f"unknown merge mode {mode!r}; choose from {MERGE_MODES}")
    dirs = [Path(d) for d in directories]
    if not dirs:
        raise ShardError("merge: no folders given")
    if out is None:
        if len({d.resolve() for d in dirs}) > 1:
            raise ShardError("merge: several folders given; say where to merge them with --out")
        out = dirs[0]
    out = Path(out)
    parts = find_parts(dirs)
    if not parts:
        raise ShardError(f"no part manifests ({PART_GLOB}) in {', '.join(map(str, dirs))}")

    _check_parts_agree(parts)
    _check_parts_complete(parts, dirs)
    first = parts[0][1]
    planned = [p[0] for p in first["planned"]]
    _check_plan_owned(parts, planned)
    entries, skipped_by_task = _listed_shards(parts, out, checksums)
    # checked, now written: locked, so no synth or other merge writes there meanwhile
    with FolderLock(out):
        _place_shards(planned, entries, out, mode)
        shards = [ShardInfo(**entries[n][0]) for n in planned if n in entries]
        meta = {
            "dataset": first["dataset"],
            "version": first["version"],
            "config": first["config"],
            "skipped": [s for s in first.get("skipped", []) if "line" in s]  # split lines
            + [s for n in planned for s in skipped_by_task.get(n, [])],
        }
        return write_manifest(out, shards, meta)


Parts = list[tuple[Path, dict]]  # (part manifest path, its document), as find_parts gives them
Listed = dict[str, tuple[dict, Path]]  # shard file -> (its manifest entry, where it is now)


def _check_parts_agree(parts: Parts) -> None:
    """ShardError unless every part is one of the same number of parts as the first, of the
    same configuration, dataset and version, and planned the same shards."""
    first_path, first = parts[0]
    count = first["part"]["count"]
    for path, doc in parts[1:]:
        if doc["part"]["count"] != count:
            raise ShardError(
                f"{path} is a part of {doc['part']['count']} but {first_path} of {count}: "
                "parts of different --num-shards runs"
            )
        for key in ("config", "dataset", "version"):
            if doc.get(key) != first.get(key):
                what = (
                    _config_difference(doc["config"], first["config"])
                    if key == "config"
                    else f"{doc.get(key)!r} vs {first.get(key)!r}"
                )
                raise ShardError(
                    f"{path} and {first_path} come from different runs: {key} differs ({what})"
                )
        if doc["planned"] != first["planned"]:
            raise ShardError(
                f"{path} and {first_path} planned different shards (same configuration but "
                "different input lists?)"
            )


def _check_parts_complete(parts: Parts, dirs: list[Path]) -> None:
    """ShardError unless each part index of ``0..count - 1`` is there exactly once (``dirs``:
    the folders searched, for the message)."""
    count = parts[0][1]["part"]["count"]
    by_index: dict[int, tuple[Path, dict]] = {}
    for path, doc in parts:
        k = doc["part"]["index"]
        if k in by_index:
            raise ShardError(f"part {k} of {count} twice: {by_index[k][0]} and {path}")
        by_index[k] = (path, doc)
    missing = [k for k in range(count) if k not in by_index]
    if missing:
        names = ", ".join(part_manifest_name(k, count) for k in missing)
        raise ShardError(
            f"missing part(s) {missing} of {count}: no {names} in {', '.join(map(str, dirs))}"
        )


def _check_plan_owned(parts: Parts, planned: list[str]) -> None:
    """ShardError unless every shard of ``planned`` is the task of exactly one part and no
    part has a task outside the plan."""
    owner: dict[str, Path] = {}
    for path, doc in parts:
        for name in doc["tasks"]:
            if name in owner:
                raise ShardError(f"shard {name} belongs to two parts: {owner[name]} and {path}")
            owner[name] = path
    unknown = sorted(set(owner) - set(planned))
    if unknown:
        raise ShardError(f"{owner[unknown[0]]}: lists {unknown[0]}, which is not in the plan")
    absent = [n for n in planned if n not in owner]
    if absent:
        more = f" (and {len(absent) - 1} more)" if len(absent) > 1 else ""
        raise ShardError(f"planned shard {absent[0]}{more} is in no part")


def _listed_shards(
    parts: Parts, out: Path, checksums: bool
) -> tuple[Listed, dict[str, list[dict]]]:
    """Every shard the parts list, found beside its part manifest (or already in ``out``,
    moved there by an earlier, interrupted merge) with the listed size and, with
    ``checksums``, SHA-256; and the skipped frames of each task. ShardError for a shard listed
    twice, one not among its part's tasks and one missing or changed."""
    entries: Listed = {}
    skipped_by_task: dict[str, list[dict]] = {}
    for path, doc in parts:
        tasks = set(doc["tasks"])
        for e in doc["shards"]:
            name = e["file"]
            if name not in tasks:
                raise ShardError(f"{path}: lists shard {name} that is not one of its tasks")
            if name in entries:
                raise ShardError(f"shard {name} listed twice: {entries[name][1]} and {path}")
            src = path.parent / name
            if not src.is_file() and (out / name).is_file():
                src = out / name  # moved there by an earlier, interrupted merge
            if not src.is_file():
                raise ShardError(f"{src}: listed in {path} but missing")
            if src.stat().st_size != e["bytes"]:
                raise ShardError(f"{src}: {src.stat().st_size} bytes, {path} says {e['bytes']}")
            if checksums and sha256_file(src) != e["sha256"]:
                raise ShardError(f"{src}: checksum differs from {path} (file changed or corrupt)")
            entries[name] = (e, src)
        skipped_by_task.update(doc.get("skipped_by_task", {}))
    return entries, skipped_by_task


def _place_shards(planned: list[str], entries: Listed, out: Path, mode: str) -> None:
    """Copy, hard-link or move (``mode``) each listed shard into ``out`` in plan order, but for
    one already there: the same file, or one of the listed size and SHA-256."""
    for name in planned:
        if name not in entries:
            continue
        e, src = entries[name]
        dst = out / name
        if dst.exists() and (
            dst.resolve() == src.resolve()
            or dst.stat().st_size == e["bytes"]
            and sha256_file(dst) == e["sha256"]
        ):
            continue  # already in place (the same folder, or an earlier merge got this far)
        _transfer(src, dst, mode)


def check_schema(path: Path) -> list[str]:
    """Schema problems of one shard file (empty list = fine)."""
    try:
        f = h5py.File(path, "r")
    except H5_ERRORS as e:
        return [f"{path}: not a readable HDF5 file ({describe_h5(e)})"]
    with f:
        try:
            return _schema_problems(path, f)
        except H5_ERRORS as e:
            return [f"{path}: {_unparseable(e)}"]


def _unparseable(e: BaseException) -> str:
    return f"damaged: its HDF5 metadata cannot be parsed ({describe_h5(e)}); {REDO}"


def _schema_problems(path: Path, f: h5py.File) -> list[str]:
    problems: list[str] = []
    for name in REQUIRED:
        if name not in f:
            problems.append(f"{path}: missing dataset '{name}'")
    for name in REQUIRED_ATTRS:
        if name not in f.attrs:
            problems.append(f"{path}: missing attribute '{name}'")
    try:
        check_format(f.attrs.get("format_version"), path)
    except ShardError as e:
        problems.append(str(e))
    if problems:
        return problems
    n_c, n_d = f["clean"].shape[0], f["degraded"].shape[0]
    w, h = (int(x) for x in f.attrs["size"])
    if f["clean"].dtype != np.uint8 or f["clean"].shape[1:] != (h, w, 3):
        problems.append(f"{path}: 'clean' is {f['clean'].dtype} {f['clean'].shape}")
    if f["degraded"].dtype != np.uint8 or f["degraded"].shape[1:] != (h, w, 3):
        problems.append(f"{path}: 'degraded' is {f['degraded'].dtype} {f['degraded'].shape}")
    for name, n in (
        ("depth", n_c),
        ("source", n_c),
        ("intrinsics", n_c),
        ("clean_index", n_d),
        ("params", n_d),
    ):
        if f[name].shape[0] != n:
            problems.append(f"{path}: '{name}' has {f[name].shape[0]} rows, expected {n}")
    for name in ("depth_gt", "lanes", "h_samples", "depth_record"):
        if name in f and f[name].shape[0] != n_c:
            problems.append(f"{path}: '{name}' has {f[name].shape[0]} rows, expected {n_c}")
    problems += _depth_record_problems(path, f)
    problems += _sequence_problems(path, f, n_c, n_d)
    wanted = set(PARAMS_DTYPE.names or ())
    if _version_tuple(f.attrs.get("format_version")) < OPTICS_SINCE:
        wanted -= set(OPTICS_FIELDS)  # older shards: the lens was the camera's own
    if f["params"].dtype.names is None or wanted - set(f["params"].dtype.names):
        problems.append(f"{path}: 'params' lacks fields of the parameter table")
    if "boxes" in f:
        problems += _box_problems(path, f["boxes"], n_c)
    ci = f["clean_index"][:]
    if ci.size and (ci.min() < 0 or ci.max() >= n_c):
        problems.append(f"{path}: 'clean_index' points outside 'clean'")
    return problems


def _sequence_problems(path: Path, f: h5py.File, n_clean: int, n_degraded: int) -> list[str]:
    """Schema problems of a shard's sequence tables (both required in a format 1.4 shard, and
    from format 1.5 in a shard whose configuration has sequences)."""
    version = _version_tuple(f.attrs.get("format_version"))
    if version == SEQUENCES_SINCE:
        why = "format 1.4 carries sequences"
    elif version > SEQUENCES_SINCE and _config_has_sequences(f):
        why = "its configuration has sequences"
    elif "sequence" in f or "sequence_id" in f:
        why = "it carries sequences"
    else:
        return []
    problems = []
    for name, n in (("sequence_id", n_clean), ("sequence", n_degraded)):
        if name not in f:
            problems.append(f"{path}: missing dataset '{name}' ({why})")
        elif f[name].shape[0] != n:
            problems.append(f"{path}: '{name}' has {f[name].shape[0]} rows, expected {n}")
    if "sequence" in f and set(SEQUENCE_DTYPE.names or ()) - set(f["sequence"].dtype.names or ()):
        problems.append(f"{path}: 'sequence' lacks fields of the sequence table")
    return problems


def _config_has_sequences(f: h5py.File) -> bool:
    """Whether the ``config`` attribute of shard ``f`` is that of a run with sequences."""
    try:
        config = json.loads(_text_attr(f.attrs.get("config")) or "{}")
    except ValueError:
        return False
    return isinstance(config, dict) and config.get("sequences") is not None


def _depth_record_problems(path: Path, f: h5py.File) -> list[str]:
    """Schema problems of a shard's ``depth_record`` table (required from format 1.1)."""
    if "depth_record" not in f:
        if _version_tuple(f.attrs.get("format_version")) >= DEPTH_RECORD_SINCE:
            since = ".".join(map(str, DEPTH_RECORD_SINCE))
            return [
                f"{path}: missing dataset 'depth_record' (every shard of format {since} on has one)"
            ]
        return []
    names = f["depth_record"].dtype.names or ()
    if set(DEPTH_RECORD_DTYPE.names or ()) - set(names):
        return [f"{path}: 'depth_record' lacks fields of the depth record table"]
    return []


def _box_problems(path: Path, boxes: h5py.Dataset, n_clean: int) -> list[str]:
    """Schema problems of a shard's ``boxes`` table."""
    names = boxes.dtype.names or ()
    if set(BOX_DTYPE.names or ()) - set(names):
        return [f"{path}: 'boxes' lacks fields of the box table"]
    ci = boxes["clean_index"] if boxes.shape[0] else np.zeros(0, np.int64)
    if ci.size and (ci.min() < 0 or ci.max() >= n_clean or (np.diff(ci) < 0).any()):
        return [f"{path}: 'boxes' clean_index is not ascending within 'clean'"]
    return []


def describe_h5(e: BaseException) -> str:
    """HDF5's message of a failed read without its error-stack detail."""
    return str(e).split("\n")[0].strip()


def check_chunks(path: str | os.PathLike) -> list[str]:
    """Chunks of a shard file that fail their checksum or do not decode (empty list = fine).

    Reads every chunk of every dataset: for shards that a manifest does not vouch for."""
    problems = []
    try:
        f = h5py.File(path, "r")
    except H5_ERRORS as e:
        return [f"{path}: not a readable HDF5 file ({describe_h5(e)})"]
    with f:
        try:
            items = [(name, f[name]) for name in f]
        except H5_ERRORS as e:
            return [f"{path}: {_unparseable(e)}"]
        for name, ds in items:
            if not isinstance(ds, h5py.Dataset):
                continue
            step = ds.chunks[0] if ds.chunks else max(ds.shape[0], 1)
            for start in range(0, ds.shape[0], step):
                try:
                    ds[start : start + step]
                except H5_ERRORS as e:
                    problems.append(
                        f"{path}: '{name}' rows {start}..{min(start + step, ds.shape[0]) - 1} "
                        f"are corrupt ({describe_h5(e)})"
                    )
    return problems


def check_shard(
    path: str | os.PathLike,
    entry: dict | None = None,
    manifest_config: dict | None = None,
    chunks: bool = False,
) -> list[str]:
    """Every problem :func:`open_shard` finds in the shard at ``path`` (metadata, content
    digest, identity against its name, its manifest ``entry`` and ``manifest_config``; empty =
    fine), all of them for the identity, and with ``chunks`` every chunk read as well
    (:func:`check_chunks`)."""
    path = Path(path)
    try:
        f = _open_checked(path, entry, manifest_config, identity=False)
    except ShardError as e:
        problems = [str(e)]
    else:
        with f:
            try:
                problems = identity_problems(
                    path,
                    shard_identity(f),
                    entry,
                    _text_attr(f.attrs.get("config")),
                    manifest_config,
                )
                _check_listed_digest(f, path, entry)
            except ShardError as e:
                problems.append(str(e))
            except H5_ERRORS as e:
                problems = [f"{path}: {_unparseable(e)}"]
    if chunks:
        problems += [p for p in check_chunks(path) if p not in problems]
    return problems


def verify(directory: str | os.PathLike, checksums: bool = True) -> list[str]:
    """Every problem with a shard folder: manifest, files, checksums, content digests, identity
    (split, shard index, frame range, counts, configuration against the file's name and its
    manifest entry), schema. Empty = valid.

    A manifest that lists no shard is a problem: nothing was written (every frame skipped, or
    no frame planned)."""
    directory = Path(directory)
    try:
        doc = read_manifest(directory)
    except ShardError as e:
        return [str(e)]
    if not doc["shards"]:
        skipped = doc.get("skipped") or []
        why = f"; {len(skipped)} frames were skipped, listed under 'skipped'" if skipped else ""
        return [f"{directory / MANIFEST}: lists no shards (the run wrote nothing{why})"]
    problems = []
    config = doc.get("config") if isinstance(doc.get("config"), dict) else None
    for entry in doc["shards"]:
        path = directory / entry["file"]
        if not path.is_file():
            problems.append(f"{path}: listed in the manifest but missing")
            continue
        changed = checksums and sha256_file(path) != entry["sha256"]
        if changed:
            problems.append(f"{path}: checksum mismatch (file changed or corrupt)")
        # what changed: the digest, the identity, and for changed bytes every chunk
        found = check_shard(path, entry, config, chunks=changed)
        problems += found
        if not found:
            problems += check_schema(path)
    return problems


# The version-0 superblock of every shard (``libver="earliest"``, h5py's defaults), byte by byte:
# signature; versions (superblock, free space, root group table, reserved, shared header
# messages), sizes of offsets and lengths (8, 8), reserved; group leaf and internal node K (4,
# 16); consistency flags. HDF5 itself ignores some of these on reading, so a flipped bit there
# read silently.
SUPERBLOCK_HEAD = b"\x89HDF\r\n\x1a\n" + bytes([0, 0, 0, 0, 0, 8, 8, 0, 4, 0, 16, 0, 0, 0, 0, 0])
SUPERBLOCK_SIZE = 96  # bytes: the 56 above and the root group's 40-byte symbol table entry
_UNDEF = b"\xff" * 8  # HDF5's undefined address


def superblock_problem(path: Path, userblock: int = 0) -> str | None:
    """What is wrong with the superblock of the shard file at ``path`` (None: nothing), every
    field checked, those HDF5 ignores on reading too: the constants of
    :data:`SUPERBLOCK_HEAD`, base address ``userblock`` (where the superblock is: 0, or
    :data:`USERBLOCK` from format 1.3), no free-space or driver block, the end-of-file
    address equal to the file's size, and the root group's entry (name offset 0, a cached
    group whose B-tree and local heap addresses point at a ``TREE`` and a ``HEAP``)."""
    with open(path, "rb") as fh:
        fh.seek(userblock)
        head = fh.read(SUPERBLOCK_SIZE)
        u = [int.from_bytes(head[i : i + 8], "little") for i in range(24, SUPERBLOCK_SIZE, 8)]
        base, _, eof, _, name, _, cache, btree, heap = u
        signatures = []
        for addr in (btree, heap):
            fh.seek(min(userblock + addr, 2**62))
            signatures.append(fh.read(4))
    size = path.stat().st_size
    if len(head) < SUPERBLOCK_SIZE or head[:24] != SUPERBLOCK_HEAD:
        return "its superblock's header is damaged (versions, sizes or B-tree K)"
    if base != userblock or head[32:40] != _UNDEF or head[48:56] != _UNDEF:
        return "its superblock's addresses are damaged (base, free space or driver block)"
    if eof != size:
        return f"its superblock's end-of-file address is {eof}, the file has {size} bytes"
    if name != 0 or cache != 1 or signatures != [b"TREE", b"HEAP"]:
        return "its superblock's root group entry is damaged"
    return None


def _open_checked(
    path: Path, entry: dict | None, manifest_config: dict | None, identity: bool = True
) -> h5py.File:
    if not path.is_file():
        raise ShardError(f"{path}: listed in the manifest but missing")
    try:
        f = h5py.File(path, "r")
    except H5_ERRORS as e:
        raise ShardError(
            f"{path}: not a readable HDF5 file ({describe_h5(e)}); truncated, damaged or not a "
            f"shard: {REDO}"
        ) from e
    try:
        try:
            problem = superblock_problem(path, f.userblock_size)
            if problem:
                raise ShardError(f"{path}: damaged: {problem}; {REDO}")
            check_format(f.attrs.get("format_version"), path)
            missing = [n for n in REQUIRED if n not in f]
            missing += [f"attribute {n}" for n in REQUIRED_ATTRS if n not in f.attrs]
            if missing:
                raise ShardError(
                    f"{path}: lacks {', '.join(missing)} (an older or foreign shard layout); "
                    "synthesise it again with this weathergen"
                )
            check_digest(f, path, listed=entry is not None and DIGEST_ATTR in entry)
            _check_file_checksum(f, path)
            if identity:
                problems = identity_problems(
                    path,
                    shard_identity(f),
                    entry,
                    _text_attr(f.attrs.get("config")),
                    manifest_config,
                )
                if problems:
                    first, *more = problems
                    raise ShardError(
                        "; ".join([first] + [p.removeprefix(f"{path}: ") for p in more])
                    )
                _check_listed_digest(f, path, entry)
        except ShardError:
            raise
        except H5_ERRORS as e:
            raise ShardError(f"{path}: {_unparseable(e)}") from e
    except BaseException:
        f.close()
        raise
    return f


def open_shard(
    path: Path, entry: dict | None = None, manifest_config: dict | None = None
) -> h5py.File:
    """One shard file open for reading, checked: readable HDF5 (not truncated) whose metadata
    all parses, of this reader's major format version, with every dataset and attribute of the
    schema, its content digest intact (:func:`check_digest`), its whole-file checksum too
    (format 1.3 on: every byte, :func:`check_file_checksum`), and the shard its name says (and,
    given them, its manifest ``entry`` and the manifest's configuration): else a ShardError
    naming the file and what failed."""
    return _open_checked(Path(path), entry, manifest_config)


def resume_facts(path: Path) -> tuple[str | None, dict, str | None]:
    """What a rerun needs of the finished shard at ``path`` to keep it: its ``config``
    attribute, what it says it is (:func:`shard_identity`) and, for a shard of a format before
    1.3 (no content digest or no whole-file checksum), what it lacks, naming the file (else
    None). Opened checked (:func:`open_shard`): a ShardError when any check fails."""
    with contextlib.closing(open_shard(path)) as f:
        fmt = f.attrs.get("format_version")
        lacks = None
        if f.attrs.get(DIGEST_ATTR) is None:
            lacks = f"{path}: written in format {fmt}, without a content digest"
        elif not f.userblock_size:
            lacks = f"{path}: written in format {fmt}, without a whole-file checksum"
        return f.attrs.get("config"), shard_identity(f), lacks


class ShardSet:
    """Read-only view of the degraded/clean pairs of a shard folder (optionally one split).

    Indexing is over degraded images. File handles open lazily per process, so the object can
    be handed to DataLoader workers (each opens its own).
    """

    def __init__(self, directory: str | os.PathLike, split: str | None = None):
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        entries = [e for e in self.manifest["shards"] if split is None or e["split"] == split]
        if not entries:
            have = sorted({e["split"] for e in self.manifest["shards"]})
            raise ShardError(f"{self.directory}: no shards for split {split!r} (have {have})")
        self.split = split
        self.entries = entries
        self.files = [self.directory / e["file"] for e in entries]
        counts = np.array([e["n_degraded"] for e in entries], np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)])
        clean_counts = np.array([e["n_clean"] for e in entries], np.int64)
        self._clean_offsets = np.concatenate([[0], np.cumsum(clean_counts)])
        self._handles: dict[int, h5py.File] = {}
        self._box_rows: dict[int, np.ndarray] = {}
        self._pid: int | None = None

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def n_clean(self) -> int:
        return int(self._clean_offsets[-1])

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"], state["_box_rows"], state["_pid"] = {}, {}, None
        # the files whose checksum held here: a DataLoader worker does not hash them again
        # (it still compares each file's stat with the one they were checked under)
        keys = [str(p.resolve()) for p in self.files]
        state["_checked"] = {k: _CHECKED[k] for k in keys if k in _CHECKED}
        return state

    def __setstate__(self, state: dict) -> None:
        for k, v in state.pop("_checked", {}).items():
            _CHECKED.setdefault(k, v)
        self.__dict__.update(state)

    def check_files(self) -> None:
        """Check the whole-file checksum of every shard of the view now
        (:func:`check_file_checksum`; ShardError naming the first that fails), once per
        process: a loader calls it before it hands the view to its workers, which then reopen
        the files without hashing them again."""
        for path in self.files:
            check_file_checksum(path)

    def _file(self, k: int) -> h5py.File:
        if self._pid != os.getpid():
            self._handles, self._box_rows, self._pid = {}, {}, os.getpid()
        if k not in self._handles:
            config = self.manifest.get("config")
            self._handles[k] = open_shard(
                self.files[k], self.entries[k], config if isinstance(config, dict) else None
            )
        return self._handles[k]

    def locate(self, index: int) -> tuple[int, int]:
        """(shard number, row in that shard) of degraded image ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return k, int(index - self._offsets[k])

    def _read(self, k: int, name: str, sel=slice(None), index: int | None = None):
        """``dataset[sel]`` of shard ``k``; a chunk that fails its checksum or does not decode
        is a ShardError naming the shard, the image (or row) and the sample."""
        f = self._file(k)
        try:
            return f[name][sel]
        except H5_ERRORS as e:
            what = "image" if name in ("clean", "degraded") else "row"
            where = f"{name} {what} {sel}" if isinstance(sel, int) else f"'{name}'"
            sample = f" (sample {index})" if index is not None else ""
            raise ShardError(
                f"{self.files[k]}: {where}{sample} is corrupt: its chunk fails the checksum or "
                f"does not decode ({describe_h5(e)}); rerun the synth that wrote it to redo the "
                "shard"
            ) from e

    def _text(self, k: int, row: int, index: int | None = None) -> str:
        src = self._read(k, "source", row, index)
        return src.decode() if isinstance(src, bytes) else str(src)

    def attrs(self, k: int = 0) -> dict:
        """Attributes of shard ``k`` (JSON ones decoded)."""
        f = self._file(k)
        out = {}
        for key, v in f.attrs.items():
            if key == DIGEST_TABLE_ATTR:
                continue
            if key in ("camera", "config", "skipped"):
                v = json.loads(v)
            out[key] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    def _shard_camera(self, k: int):
        from weathergen.camera import Camera

        return Camera(**json.loads(self._file(k).attrs["camera"]))

    def _params(self, k: int, sel=slice(None), index: int | None = None) -> np.ndarray:
        """``params[sel]`` of shard ``k`` as :data:`~weathergen.sampling.PARAMS_DTYPE` rows
        (a shard older than format 1.5: its lens filled in, :func:`~weathergen.sampling.
        upgrade_rows`)."""
        rows = self._read(k, "params", sel, index)
        if rows.dtype != PARAMS_DTYPE:
            rows = upgrade_rows(rows, self._shard_camera(k))
        return rows

    def camera(self, index: int):
        """The output-size :class:`~weathergen.camera.Camera` of sample ``index``, with the
        lens (f-number, focus) its variant was seen through."""
        from dataclasses import replace

        k, row = self.locate(index)
        ci = int(self._read(k, "clean_index", row, index))
        fx, fy, cx, cy = (float(x) for x in self._read(k, "intrinsics", ci, index))
        camera = replace(self._shard_camera(k), fx=fx, fy=fy, cx=cx, cy=cy)
        params = self._params(k, row, index)
        if np.isfinite(params["f_number"]):
            camera = camera.with_optics(float(params["f_number"]), float(params["focus_m"]))
        return camera

    def clean_id(self, index: int) -> int:
        """Number (0 .. n_clean - 1, over this view's shards) of the clean frame behind degraded
        sample ``index``."""
        k, row = self.locate(index)
        return int(self._clean_offsets[k]) + int(self._read(k, "clean_index", row, index))

    def clean_ids(self) -> np.ndarray:
        """``clean_id`` of every degraded sample, in index order (int64, read in one pass)."""
        parts = [
            self._clean_offsets[k] + self._read(k, "clean_index").astype(np.int64)
            for k in range(len(self.files))
        ]
        return np.concatenate(parts).astype(np.int64)

    def clean_groups(self) -> dict[int, list[int]]:
        """clean id -> the degraded sample indices made from that frame (ascending)."""
        groups: dict[int, list[int]] = {}
        for index, cid in enumerate(self.clean_ids().tolist()):
            groups.setdefault(int(cid), []).append(index)
        return groups

    def source(self, index: int) -> str:
        """The ``source`` string (dataset path / id) of sample ``index``, without its images."""
        k, row = self.locate(index)
        return self._text(k, int(self._read(k, "clean_index", row, index)), index)

    def depth_record(self, index: int) -> dict:
        """Where the depth of sample ``index``'s clean frame came from: ``depth_source``
        (lidar, stereo, lidar+stereo, file, prior, model, scene; unknown for shards older than
        format 1.1), ``horizon_v`` (pixels at the shard's size) and ``horizon_source`` of the
        ground prior, ``depth_model_kind`` / ``_scale`` / ``_shift`` / ``_residual`` of a learned
        model; NaN or "" where a field does not apply (:data:`DEPTH_RECORD_DTYPE`)."""
        k, row = self.locate(index)
        if "depth_record" not in self._file(k):
            return depth_record_dict(depth_record_row({})[0])
        ci = int(self._read(k, "clean_index", row, index))
        return depth_record_dict(self._read(k, "depth_record", ci, index))

    def depth_records(self) -> np.ndarray:
        """The depth record of every clean frame, in clean-id order (:meth:`clean_id`), as
        :data:`DEPTH_RECORD_DTYPE` rows (read in one pass)."""
        parts = []
        for k in range(len(self.files)):
            f = self._file(k)
            if "depth_record" in f:
                parts.append(self._read(k, "depth_record"))
            else:
                parts.append(np.repeat(depth_record_row({}), f["clean"].shape[0]))
        return np.concatenate(parts)

    @property
    def has_boxes(self) -> bool:
        """Whether the shards carry object labels (``boxes``)."""
        return "boxes" in self._file(0)

    def _boxes_of(self, k: int, ci: int) -> np.ndarray:
        f = self._file(k)
        if k not in self._box_rows:
            column = f["boxes"]["clean_index"] if f["boxes"].shape[0] else np.zeros(0, np.int64)
            self._box_rows[k] = np.searchsorted(column, np.arange(f["clean"].shape[0] + 1))
        start, stop = self._box_rows[k][ci], self._box_rows[k][ci + 1]
        return f["boxes"][start:stop] if stop > start else np.zeros(0, f["boxes"].dtype)

    def boxes(self, index: int) -> np.ndarray:
        """The labelled objects of sample ``index``'s clean frame: BOX_DTYPE rows
        (:mod:`weathergen.boxes`; ``type`` is ASCII bytes, ``bbox`` x1 y1 x2 y2 in
        pixels of the shard's size, the 3D box in metres). ShardError when the shards store
        no boxes."""
        k, row = self.locate(index)
        f = self._file(k)
        if "boxes" not in f:
            raise ShardError(f"{self.files[k]}: no 'boxes' (only KITTI object shards have them)")
        return self._boxes_of(k, int(f["clean_index"][row]))

    def depth(self, index: int) -> np.ndarray:
        """The z-depth map (float32 metres, +inf = sky) of sample ``index``'s clean frame."""
        k, row = self.locate(index)
        ci = int(self._read(k, "clean_index", row, index))
        return self._read(k, "depth", ci, index)

    def clean_frame(self, clean_id: int) -> dict:
        """Clean frame ``clean_id`` (0 .. :attr:`n_clean` - 1, as :meth:`clean_id` numbers
        them) without reading any degraded image: ``clean`` (uint8 RGB), ``depth`` (float32
        z-depth in metres, +inf = sky), ``camera`` (at the shard's size), ``source`` and the
        shard's ``frame_seed``. What :mod:`weathergen.transforms` renders new weather on."""
        from dataclasses import replace

        from weathergen.camera import Camera

        if not 0 <= clean_id < self.n_clean:
            raise IndexError(f"clean frame {clean_id} out of range for {self.n_clean} frames")
        k = int(np.searchsorted(self._clean_offsets, clean_id, side="right") - 1)
        ci = int(clean_id - self._clean_offsets[k])
        fx, fy, cx, cy = (float(x) for x in self._read(k, "intrinsics", ci))
        camera = Camera(**json.loads(self._file(k).attrs["camera"]))
        return {
            "clean": self._read(k, "clean", ci),
            "depth": self._read(k, "depth", ci),
            "camera": replace(camera, fx=fx, fy=fy, cx=cx, cy=cy),
            "source": self._text(k, ci),
            "frame_seed": int(self._read(k, "frame_seed", ci)),
        }

    def pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(degraded, clean) uint8 RGB images of sample ``index``."""
        k, row = self.locate(index)
        ci = int(self._read(k, "clean_index", row, index))
        return self._read(k, "degraded", row, index), self._read(k, "clean", ci, index)

    def sample(self, index: int) -> dict:
        """Everything about sample ``index``: images, depth, labels (``depth_gt``, ``lanes`` /
        ``h_samples``, ``boxes`` as in :meth:`boxes`, where stored), parameters and source."""
        k, row = self.locate(index)
        ci = int(self._read(k, "clean_index", row, index))
        out = {
            "degraded": self._read(k, "degraded", row, index),
            "clean": self._read(k, "clean", ci, index),
            "depth": self._read(k, "depth", ci, index),
            "params": self._params(k, row, index),
            "source": self._text(k, ci, index),
            "intrinsics": self._read(k, "intrinsics", ci, index),
            "clean_id": int(self._clean_offsets[k] + ci),
        }
        for name in ("depth_gt", "lanes", "h_samples"):
            if name in self._file(k):
                out[name] = self._read(k, name, ci, index)
        if "boxes" in self._file(k):
            out["boxes"] = self._boxes_of(k, ci)
        return out

    __getitem__ = sample

    @property
    def has_sequences(self) -> bool:
        """Whether the shards carry sequences (``synth --sequences``; format 1.4 on)."""
        return "sequence" in self._file(0)

    def sequence(self, index: int) -> dict | None:
        """Sample ``index``'s place in its sequence: ``id``, ``frame``, ``time_s`` and its
        ``row`` (:data:`~weathergen.sequences.SEQUENCE_DTYPE`, what
        :func:`weathergen.sequences.replay` takes); None for shards without sequences (older
        than format 1.4, or written without ``--sequences``)."""
        k, row = self.locate(index)
        if "sequence" not in self._file(k):
            return None
        ci = int(self._read(k, "clean_index", row, index))
        seq = self._read(k, "sequence", row, index)
        text = bytes(self._read(k, "sequence_id", ci, index))
        return {
            "id": text.decode("utf-8", "surrogateescape"),
            "frame": int(seq["sequence_frame"]),
            "time_s": float(seq["time_s"]),
            "row": seq,
        }

    def sequence_rows(self) -> np.ndarray | None:
        """The :data:`~weathergen.sequences.SEQUENCE_DTYPE` row of every sample, concatenated
        (None without sequences)."""
        if not self.has_sequences:
            return None
        return np.concatenate([self._read(k, "sequence") for k in range(len(self.files))])

    def params(self) -> np.ndarray:
        """The parameter rows of every sample, concatenated."""
        return np.concatenate([self._params(k) for k in range(len(self.files))])

    def __iter__(self) -> Iterator[dict]:
        for i in range(len(self)):
            yield self.sample(i)

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}


def open_shards(directory: str | os.PathLike, split: str | None = None) -> ShardSet:
    """Open the shards of a folder written by ``weathergen synth`` (optionally one split)."""
    return ShardSet(directory, split)
