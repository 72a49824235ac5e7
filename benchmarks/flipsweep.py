"""Byte-flip sweep over every region of a shard (issue 26 part 5).

A shard is mapped into the regions of its HDF5 file (byte ranges, found with h5py's low-level
API and the on-disk format: the superblock at 0, the object headers at the addresses
``h5py.h5o.get_info`` gives, the ``TREE`` / ``HEAP`` / ``SNOD`` / ``GCOL`` structures they and
the superblock point to, each dataset's chunks from ``get_chunk_info``), and "slack": the
bytes no structure's live content covers (unused B-tree and symbol-node slots, heap free space,
NIL padding messages, gaps). One bit is flipped at each of a few offsets spread over a region,
each in a fresh copy of the folder, and three things are checked there:

* reader: ``weathergen.open_shards(...)`` reading every value (attributes, strings, images,
  depth, tables) raises a ShardError naming the file; "values unchanged" where it reads without
  error and returns exactly what the undisturbed shard gives (the flip touched nothing read);
* verify: ``weathergen.shards.verify`` reports a problem naming the file;
* rerun: ``weathergen synth`` run again into the folder, with its manifest and with the
  manifest deleted (a run killed before writing it), rewrites the shard byte-identical to the
  undisturbed one.

Each trial runs in its own process (a damaged HDF5 file must not take the sweep down with it).
``benchmarks/faults.py`` runs the sweep and writes its table into ``benchmarks/FAULTS.md``;
``python benchmarks/flipsweep.py`` runs it alone.  Sizes in pixels, offsets in bytes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARD = "train-00000.h5"  # the shard flipped; the test split's shard stays intact
SIZE = (192, 96)
FRAMES = 2  # demo frames per split, one shard each
PER_REGION = 8  # offsets flipped per region (fewer where the region is smaller)
OH_PREFIX = 16  # bytes of a version-1 object header's prefix (with its alignment padding)
NIL, LAYOUT, ATTRIBUTE, CONTINUATION = 0x0000, 0x0008, 0x000C, 0x0010
USERBLOCK, HEADER = 512, 72  # format 1.3: the userblock and its checksum header's fields


def synth_config(size: tuple[int, int] = SIZE, frames: int = FRAMES):
    """The sweep's synthesis: ``frames`` demo frames a split at ``size``, one shard each."""
    from weathergen.pipeline import SynthConfig

    return SynthConfig(
        dataset="demo",
        size=size,
        shard_size=frames,
        limit=frames,
        dataset_options={"n_frames": frames},
    )


# -- the map of a shard --------------------------------------------------------------------------


@dataclass
class Region:
    name: str
    ranges: list[tuple[int, int]] = field(default_factory=list)  # [start, stop) byte ranges

    @property
    def size(self) -> int:
        return sum(b - a for a, b in self.ranges)

    def offsets(self, n: int) -> list[int]:
        """``n`` offsets spread evenly over the region's bytes, the middles of ``n`` equal
        parts (all of its bytes where fewer)."""
        total = self.size
        picks = (
            sorted({int((i + 0.5) * total / n) for i in range(n)}) if total > n else range(total)
        )
        out = []
        for k in picks:
            for a, b in self.ranges:
                if k < b - a:
                    out.append(a + k)
                    break
                k -= b - a
        return out


def _u(data: bytes, at: int, n: int) -> int:
    return int.from_bytes(data[at : at + n], "little")


def _messages(data: bytes, addr: int, base: int = 0) -> list[tuple[int, int, int]]:
    """(type, start, stop) of each message of the version-1 object header at ``addr``, over its
    continuation blocks (their addresses relative to the HDF5 ``base``, the userblock's size);
    start..stop covers the message's 8-byte header and its data."""
    assert data[addr] == 1, f"object header at {addr}: version {data[addr]}, not 1"
    count = _u(data, addr + 2, 2)
    blocks = [(addr + OH_PREFIX, _u(data, addr + 8, 4))]
    out: list[tuple[int, int, int]] = []
    while blocks and len(out) < count:
        at, size = blocks.pop(0)
        end = at + size
        while at + 8 <= end and len(out) < count:
            kind, length = _u(data, at, 2), _u(data, at + 2, 2)
            out.append((kind, at, at + 8 + length))
            if kind == CONTINUATION:
                blocks.append((base + _u(data, at + 8, 8), _u(data, at + 16, 8)))
            at += 8 + length
    return out


def _object_header(data: bytes, addr: int, base: int = 0) -> tuple[list[tuple[int, int]], list]:
    """(byte ranges of the header's prefix and live messages, its messages); reserved bytes,
    alignment and NIL messages' bodies (padding) are left to slack."""
    messages = _messages(data, addr, base)
    ranges = [(addr, addr + 1), (addr + 2, addr + 12)]  # version, count, references, size
    for kind, a, b in messages:  # type, size, flags; 3 reserved bytes; the data
        ranges += [(a, a + 5)] + ([] if kind == NIL else [(a + 8, b)])
    return ranges, messages


def _tree_node(data: bytes, at: int, key: int) -> tuple[int, int]:
    """[start, stop) of the live part of the version-1 B-tree node at ``at`` (its header, the
    entries in use and their keys) for keys of ``key`` bytes."""
    used = _u(data, at + 6, 2)
    return at, at + 24 + used * (key + 8) + key


def _tree_nodes(data: bytes, root: int, key: int, base: int = 0) -> list[tuple[int, int]]:
    """The live ranges of every node of the B-tree at ``root`` (children followed down; their
    addresses relative to ``base``)."""
    out, todo = [], [root]
    while todo:
        at = todo.pop()
        assert data[at : at + 4] == b"TREE", f"no B-tree node at {at}"
        out.append(_tree_node(data, at, key))
        if data[at + 5] > 0:  # an inner node: its children are nodes too
            first = at + 24 + key
            used = _u(data, at + 6, 2)
            todo += [base + _u(data, first + i * (key + 8), 8) for i in range(used)]
    return out


def shard_regions(path: str | Path) -> list[Region]:
    """The regions of the shard file at ``path``, in file order of their first byte, then
    ``last byte`` and ``slack`` (the bytes no region covers). HDF5 addresses are relative to
    the superblock's place: 0, or the userblock's size (format 1.3: the checksum header)."""
    path = Path(path)
    data = path.read_bytes()
    signature = b"\x89HDF\r\n\x1a\n"
    base = 0 if data[:8] == signature else USERBLOCK
    assert data[base : base + 8] == signature and data[base + 8] == 0, (
        f"{path}: not a version-0 superblock"
    )
    regions: dict[str, Region] = {}

    def add(name: str, a: int, b: int) -> None:
        regions.setdefault(name, Region(name)).ranges.append((a, b))

    if base:  # magic, format, algorithm, length, SHA-256; then zeros
        add("userblock: checksum header", 0, HEADER)
        add("userblock: zero padding", HEADER, base)
    add("superblock", base, base + 96)  # 56 bytes + the root group's 40-byte symbol table entry
    root_oh, root_tree, root_heap = (base + _u(data, base + k, 8) for k in (64, 80, 88))
    ranges, messages = _object_header(data, root_oh, base)
    attrs = [(a, b) for kind, a, b in messages if kind == ATTRIBUTE]
    for a, b in ranges:
        inside = any(lo <= a < hi for lo, hi in attrs)
        add(
            "attribute messages (root object header)" if inside else "root group object header",
            a,
            b,
        )
    for a, b in _tree_nodes(data, root_tree, 8, base):
        add("group B-tree (TREE)", a, b)
    # the local heap: header, then its data segment less the free blocks (link names live here)
    assert data[root_heap : root_heap + 4] == b"HEAP"
    add("local heap (HEAP)", root_heap, root_heap + 32)
    seg, seg_size, free = base + _u(data, root_heap + 24, 8), _u(data, root_heap + 8, 8), []
    head = _u(data, root_heap + 16, 8)
    while head not in (1, 2**64 - 1) and head < seg_size:  # a free block: next (1: none), size
        free.append((seg + head, seg + head + _u(data, seg + head + 8, 8)))
        head = _u(data, seg + head, 8)
    at = seg
    for a, b in sorted(free):
        if a > at:
            add("local heap (HEAP)", at, a)
        at = b
    if at < seg + seg_size:
        add("local heap (HEAP)", at, seg + seg_size)
    with h5py.File(path, "r") as f:
        names = sorted(f)
        for name in names:
            ds = f[name]
            oh = base + h5py.h5o.get_info(ds.id).addr
            ranges, messages = _object_header(data, oh, base)
            for a, b in ranges:
                add("dataset object headers", a, b)
            for kind, a, _ in messages:
                if kind == LAYOUT and data[a + 8] == 3 and data[a + 9] == 2:  # v3, chunked
                    rank = data[a + 10]  # the dataset's rank + 1
                    root = base + _u(data, a + 11, 8)
                    for lo, hi in _tree_nodes(data, root, 8 + 8 * rank, base):
                        add("chunk B-trees (TREE)", lo, hi)
            filtered = ds.id.get_create_plist().get_nfilters() > 0
            for i in range(ds.id.get_num_chunks() if ds.chunks else 0):
                info = ds.id.get_chunk_info(i)
                live = info.size  # a filtered chunk is checksummed and decoded whole
                if not filtered:  # the rows past the dataset's extent are never read
                    rows = min(ds.chunks[0], ds.shape[0] - info.chunk_offset[0])
                    live = info.size * rows // ds.chunks[0]
                add(f"chunks: {name}", info.byte_offset, info.byte_offset + live)
        sources = {s.encode() for s in f["source"].asstr()[()]} if "source" in f else set()
    # symbol-table nodes: the entries in use (name offset, object header, cache)
    k = 0
    while (k := data.find(b"SNOD", k)) >= 0:
        add("symbol-table nodes (SNOD)", k, k + 8)
        for e in range(k + 8, k + 8 + _u(data, k + 6, 2) * 40, 40):
            # an entry: name offset, object header address, cache type, 4 reserved bytes and a
            # 16-byte scratch pad that only a cached group (type 1) uses
            add("symbol-table nodes (SNOD)", e, e + (40 if _u(data, e + 16, 4) else 20))
        k += 4
    # global heap collections: header, each object's header and its data (source or attribute)
    k = 0
    while (k := data.find(b"GCOL", k)) >= 0:
        end = k + _u(data, k + 8, 8)
        add("global heap (GCOL): headers", k, k + 16)
        at = k + 16
        while at + 16 <= end:
            index, size = _u(data, at, 2), _u(data, at + 8, 8)
            if index == 0:  # the free-space object: the rest of the collection is slack
                break
            add("global heap (GCOL): headers", at, at + 16)
            body = data[at + 16 : at + 16 + size]
            kind = "source strings" if body in sources else "attribute strings"
            add(f"global heap (GCOL): {kind}", at + 16, at + 16 + size)
            at += 16 + -(-size // 8) * 8
        k = end
    ordered = sorted(regions.values(), key=lambda r: min(a for a, _ in r.ranges))
    for r in ordered:
        r.ranges.sort()
    covered = np.zeros(len(data), bool)
    for r in ordered:
        for a, b in r.ranges:
            covered[a:b] = True
    edges = np.flatnonzero(np.diff(np.r_[True, covered, True].astype(np.int8)))
    slack = Region("slack (unused slots, heap free space, NIL padding, gaps)")
    slack.ranges = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    last = next(r.name for r in ordered if any(a < len(data) <= b for a, b in r.ranges))
    ordered.append(Region(f"the file's last byte (in {last})", [(len(data) - 1, len(data))]))
    return ordered + ([slack] if slack.size else [])


# -- one trial ---------------------------------------------------------------------------------


def read_everything(folder: Path) -> list:
    """Every value the reader returns for the train split (raises what the reader raises)."""
    from weathergen.shards import open_shards

    shards = open_shards(folder, "train")
    try:
        out: list = [shards.attrs(k) for k in range(len(shards.files))]
        for i in range(len(shards)):
            s = shards.sample(i)
            out.append({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()})
            out.append(shards.depth_record(i))
        out.append(shards.params().tolist())
        return out
    finally:
        shards.close()


def _flipped(ref: Path, at: Path, offset: int, mask: int, manifest: bool) -> Path:
    shutil.copytree(ref, at)
    if not manifest:
        (at / "manifest.json").unlink()
    shard = at / SHARD
    data = bytearray(shard.read_bytes())
    data[offset] ^= mask
    shard.write_bytes(bytes(data))
    return shard


def trial(ref: str, work: str, offset: int, mask: int, size: tuple[int, int], frames: int) -> dict:
    """The three checks of one flip of ``mask`` at ``offset`` of ``ref``'s train shard, each in
    its own copy under ``work``: {"reader", "verify", "rerun", "rerun_no_manifest"}."""
    from weathergen.pipeline import run
    from weathergen.shards import ShardError, verify

    ref_dir, work_dir = Path(ref), Path(work)
    expected = read_everything(ref_dir)
    out: dict = {"offset": offset, "mask": mask}
    folder = work_dir / "read"
    shard = _flipped(ref_dir, folder, offset, mask, manifest=True)
    try:
        got = read_everything(folder)
        out["reader"] = "unchanged" if repr(got) == repr(expected) else "WRONG VALUES"
    except ShardError as e:
        out["reader"] = "detected" if str(e).startswith(f"{shard}: ") else f"unnamed: {e}"
    except Exception as e:  # noqa: BLE001 - what leaks past the reader is the finding
        out["reader"] = f"raw {type(e).__name__}: {str(e).splitlines()[0][:120]}"
    problems = verify(folder)
    out["verify"] = "detected" if any(str(shard) in p for p in problems) else "missed"
    good = (ref_dir / SHARD).read_bytes()
    for key, manifest in (("rerun", True), ("rerun_no_manifest", False)):
        folder = work_dir / key
        shard = _flipped(ref_dir, folder, offset, mask, manifest)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                run(synth_config(size, frames), folder, progress=False)
            said = any("synthesising it again" in str(w.message) for w in caught)
            if shard.read_bytes() == good:
                out[key] = "redone" if said else "identical (not redone)"
            else:
                out[key] = "kept, content intact" if not said else "redone, DIFFERS"
        except Exception as e:  # noqa: BLE001 - a rerun that fails is the finding
            out[key] = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:120]}"
    return out


def _trial_process(args: tuple) -> dict:
    """:func:`trial` in a child process: a crash of HDF5 on a damaged file is a result."""
    ref, work, offset, mask, size, frames = args
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); from benchmarks.flipsweep import trial;"
        "print(json.dumps(trial(*json.loads(sys.argv[2]))))"
    )
    payload = json.dumps([ref, work, offset, mask, list(size), frames])
    r = subprocess.run(
        [sys.executable, "-c", code, str(REPO), payload],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    shutil.rmtree(work, ignore_errors=True)
    if r.returncode:
        tail = (r.stderr.strip().splitlines() or ["(nothing)"])[-1][:120]
        crash = f"crashed (exit {r.returncode}): {tail}"
        keys = ("reader", "verify", "rerun", "rerun_no_manifest")
        return {"offset": offset, "mask": mask, **dict.fromkeys(keys, crash)}
    return json.loads(r.stdout.strip().splitlines()[-1])


# -- the sweep ----------------------------------------------------------------------------------


@dataclass
class RegionResult:
    region: Region
    trials: list[dict]

    def count(self, key: str, good: str) -> int:
        return sum(t[key] == good for t in self.trials)


def sweep(
    work: Path,
    size: tuple[int, int] = SIZE,
    frames: int = FRAMES,
    per_region: int = PER_REGION,
    jobs: int = 2,
    in_process: bool = False,
    log: Callable[[str], None] | None = None,
) -> tuple[list[RegionResult], int]:
    """Synthesise the reference folder under ``work``, flip ``per_region`` bits in each region
    of its train shard; (results per region, the shard's size in bytes). ``in_process``: the
    trials run here, one after another (the test's tiny shard), not in child processes."""
    from weathergen.pipeline import run

    ref = work / "ref"
    run(synth_config(size, frames), ref, progress=False)
    regions = shard_regions(ref / SHARD)
    plan = [(r, o, 1 << (i % 8)) for r in regions for i, o in enumerate(r.offsets(per_region))]
    args = [(str(ref), str(work / f"t{k}"), o, m, size, frames) for k, (_, o, m) in enumerate(plan)]
    if in_process:
        results = [trial(*a) for a in args]
    else:
        with ThreadPoolExecutor(jobs) as pool:
            results = list(pool.map(_trial_process, args))
    by_region = {r.name: RegionResult(r, []) for r in regions}
    for (r, _, _), res in zip(plan, results, strict=True):
        by_region[r.name].trials.append(res)
        if log is not None:
            log(f"  {r.name} @ {res['offset']}: {res['reader']} / {res['verify']} / {res['rerun']}")
    return list(by_region.values()), (ref / SHARD).stat().st_size


def _cell(rr: RegionResult, key: str, good: str, note: str = "") -> str:
    n, hit = len(rr.trials), rr.count(key, good)
    other = sorted({t[key] for t in rr.trials if t[key] != good})
    text = f"{hit}/{n}"
    if other:
        text += " (" + "; ".join(o.replace("|", "/") for o in other) + ")"
    return text + note


def sweep_table(results: list[RegionResult], shard_bytes: int, size: tuple[int, int]) -> str:
    """The Markdown table: per region, its size and the flips detected / redone."""
    lines = [
        f"| region of {SHARD} ({shard_bytes} bytes, {size[0]} x {size[1]}) | bytes | "
        "detected by the reader | detected by verify | redone by the rerun | "
        "redone by the rerun, no manifest |",
        "|---|---:|---|---|---|---|",
    ]
    for rr in results:
        lines.append(
            f"| {rr.region.name} | {rr.region.size} | {_cell(rr, 'reader', 'detected')} | "
            f"{_cell(rr, 'verify', 'detected')} | {_cell(rr, 'rerun', 'redone')} | "
            f"{_cell(rr, 'rerun_no_manifest', 'redone')} |"
        )
    return "\n".join(lines) + "\n"


def sweep_summary(results: list[RegionResult]) -> str:
    """One paragraph: the flips each check caught, and what the others did."""
    trials = [t for r in results for t in r.trials]
    n = len(trials)

    def hit(key: str, good: str) -> int:
        return sum(t[key] == good for t in trials)

    missed = [t for t in trials if t["reader"] != "detected"]
    harmless = sum(t["reader"] == "unchanged" for t in missed)
    bad_words = ("WRONG", "raw ", "crashed", "failed", "unnamed", "redone, DIFFERS")
    bad = [t for t in trials if any(str(v).startswith(bad_words) for v in t.values())]
    tail = (
        "No flip gave a wrong value, a raw h5py message, a failed rerun or a crash."
        if not bad
        else f"{len(bad)} flips went wrong: " + "; ".join(json.dumps(t) for t in bad) + "."
    )
    intact = hit("rerun_no_manifest", "kept, content intact")
    kept = f" (it keeps the {intact} whose content is intact)" if intact else ""
    others = (
        f"of the other {len(missed)}, {harmless} returned exactly the undisturbed values (bytes "
        "HDF5 does not interpret on reading)"
        if missed
        else "it misses none"
    )
    return (
        f"Of {n} flips the reader names the file for {hit('reader', 'detected')}; {others}. "
        "verify names the file "
        f"for {hit('verify', 'detected')}, the rerun redoes {hit('rerun', 'redone')} with the "
        f"manifest and {hit('rerun_no_manifest', 'redone')} without it{kept}. {tail}\n"
    )


def main() -> None:
    sys.path.insert(0, str(REPO))  # this tree's weathergen, not an installed one
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-region", type=int, default=PER_REGION, help="flips per region")
    ap.add_argument("--jobs", type=int, default=2, help="trials at once")
    ns = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="weathergen-flipsweep-") as tmp:
        results, n = sweep(Path(tmp), per_region=ns.per_region, jobs=ns.jobs, log=print)
    print(sweep_table(results, n, SIZE))
    print(sweep_summary(results))


if __name__ == "__main__":
    main()
