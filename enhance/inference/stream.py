"""Row-streamed inference: a fully convolutional enhancer run over a frame in horizontal strips,
every layer keeping only the rows its consumers still need (a line buffer per layer).

Why.  The ours nets are chains of 1x1 and depthwise convolutions over 14-132 channel maps at full
resolution.  Run layer by layer on a whole 1024 x 512 frame, each map (up to ~70 MB in float32)
is written to DRAM and read back by the next layer, so these layers are bound by memory traffic,
not arithmetic, and the live maps of a harmonic block (its links) hold ~1.7 GB.  Streamed, a
layer's new strip of ``rows`` rows is read by the next layer while it is still in cache, and
peak memory is that of the line buffers: about ``width x (rows + receptive field) x channels``,
independent of the frame height.

Exact.  Every layer computes each output row once (no halo recomputation, unlike tiling), with
the same weights, on exactly the input rows it reads on the whole frame: rows outside the frame
are zeros, as the convolution's own zero padding gives.  The result equals the whole-frame
forward up to float rounding (the kernels block the work differently; ``tests/test_stream.py``
bounds it at 1e-5 in float32).

Copies.  In float32 on the CPU, every dense 1x1 convolution runs in its matrix form
(``enhance.inference.rowgemm``): summed part by part and row piece by row piece, it reads a channel
concat
or rows spanning two chunks without materialising them, and one that a 3x3 convolution reads
writes its strip straight into a contiguous line buffer, so that halo read is a view too.
Elsewhere (autocast, CUDA) each layer runs as its module, and reads across chunks are copies.

Scope.  The network is traced with ``torch.fx`` (convolutions, BatchNorm, activations and
``enhance.inference.fuse``'s fused convolutions as leaves).  Every node must be a stride-1
convolution with
"same" zero padding, or an op that is pointwise in space (BatchNorm in eval mode, activations,
add / sub / mul, a channel concat, ``zeros_like``).  That holds for ours33 / ours71 and PReNet;
RESCAN's squeeze-excitation (a global mean) and DeRaindrop's down-sampling are not streamable and
raise :class:`NotStreamable` (callers then run the whole frame).

Schedule.  ``lag(n)`` = the rows node ``n`` trails the input by: the max over its inputs of
their lag, plus its own vertical padding (0 for pointwise ops).  When the input has delivered
rows ``[0, r)``, node ``n`` can compute rows up to ``r - lag(n)``; ``r`` advances by ``rows``
per step (past the frame's height until the deepest node has finished, so the end of the frame
drains strip by strip too); nodes run in graph order, each appending its new rows to its buffer,
and a buffer drops the rows no consumer will read again as soon as its consumers have run (a
consumer with padding ``p`` next reads from its own frontier minus ``p``).
"""

from __future__ import annotations

import copy
import inspect
import operator
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.fx as fx
from torch import Tensor, nn
from torch.nn import functional as F

from enhance.inference import rowgemm
from enhance.inference.fuse import ConcatConv2d, FusedConv2d

# the narrowest frame worth streaming when the caller leaves it to us: a layer call costs
# ~50-175 us whatever its size, and a strip's work grows with the width.  Measured, one thread,
# float32, fused, 16-row strips against the whole frame, seconds: at 1024 x 512 ours71 33.4 /
# 63.2, ours33 10.1 / 20.5, PReNet 16.1 / 23.0; at 512 x 256 ours71 7.9 / 9.2, ours33 4.0 /
# 3.2, PReNet 5.8 / 5.0; at 256 x 128 and 192 x 96 streaming is 1.1-2.6x slower
AUTO_MIN_WIDTH = 768
# rows per strip by default.  benchmarks/bench_infer.md, 1024 x 512, one thread, float32, fused,
# seconds / peak RSS rise with the first frame: ours71 whole frame 63.2 s / 1344 MB, 16-row
# strips 33.4 s / 390 MB (68 MB once warm); PReNet 23.0 s / 978 MB against 16.1 s / 140 MB.
# 32-row strips were no faster and held more memory.
DEFAULT_STREAM_ROWS = 16


class NotStreamable(ValueError):
    """The network holds an op that is neither a same-padded stride-1 conv nor pointwise."""


_POINTWISE_MODULES = (
    nn.BatchNorm2d,
    nn.ReLU,
    nn.LeakyReLU,
    nn.Sigmoid,
    nn.Tanh,
    nn.Identity,
    ConcatConv2d,  # a 1x1 convolution over a channel concat
)
_POINTWISE_FUNCTIONS = {
    torch.cat,
    torch.add,
    torch.sub,
    torch.mul,
    torch.relu,
    torch.sigmoid,
    torch.tanh,
    torch.zeros_like,
    torch.clamp,
    F.relu,
    operator.add,
    operator.sub,
    operator.mul,
    operator.truediv,
}
_POINTWISE_METHODS = {"relu", "sigmoid", "tanh", "clamp", "add", "sub", "mul", "contiguous"}


class _Tracer(fx.Tracer):
    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        if isinstance(m, (nn.Conv2d, FusedConv2d, *_POINTWISE_MODULES)):
            return True
        return super().is_leaf_module(m, qualname)


def _conv_radius(m: nn.Module, name: str) -> tuple[int, nn.Module]:
    """(vertical padding, a copy of ``m`` with no vertical padding) for a stride-1 'same' conv."""
    kh, kw = m.weight.shape[-2:]
    stride, dilation, padding = tuple(m.stride), tuple(m.dilation), m.padding
    if isinstance(padding, str) or getattr(m, "padding_mode", "zeros") != "zeros":
        raise NotStreamable(f"{name}: needs numeric zero padding, has {padding!r}")
    ph, pw = tuple(padding)
    same = all(2 * p == d * (k - 1) for p, d, k in ((ph, dilation[0], kh), (pw, dilation[1], kw)))
    if stride != (1, 1) or not same:
        raise NotStreamable(
            f"{name}: a {kh}x{kw} conv with stride {stride}, padding {padding}, dilation "
            f"{dilation} changes the frame size (needs stride 1 and 'same' padding)"
        )
    flat = copy.copy(m)  # shares the parameters; only the padding attribute differs
    flat.padding = [0, pw] if isinstance(m, FusedConv2d) else (0, pw)
    return ph, flat


class _Pool:
    """Free line buffers by shape, dtype and device: a buffer holds a strip only while its
    consumers read it (its halo rows then move to the node's ``keep``), so the nodes of one
    width share a few buffers, and streaming holds about as much memory as with copies."""

    def __init__(self) -> None:
        self.free: dict[tuple, list[Tensor]] = {}

    @staticmethod
    def _key(shape: tuple[int, ...], like: Tensor) -> tuple:
        return (tuple(shape), like.dtype, like.device)

    def take(self, shape: tuple[int, ...], like: Tensor) -> Tensor:
        free = self.free.get(self._key(shape, like))
        return free.pop() if free else _empty_channels_last(shape, like)

    def give(self, t: Tensor) -> None:
        self.free.setdefault(self._key(t.shape, t), []).append(t)


# one planned node: (fx node, vertical padding, callable on rows, module with a matrix form)
_Step = tuple[fx.Node, int, object, nn.Module | None]


@dataclass(eq=False)
class _Node:
    """One graph node at run time: ``call(*inputs)`` on rows of its inputs, and its line buffer:
    the output rows it still holds, up to ``hi``, as a list of chunks, one per step that produced
    rows (a read inside one chunk is a view; only a read across chunks, e.g. a convolution's
    halo, copies)."""

    name: str
    call: object  # callable on the substituted args, or None for the input
    args: tuple
    kwargs: dict
    inputs: list[_Node]
    radius: int  # vertical padding read around each output row (0: pointwise)
    lag: int = 0
    users: list[_Node] = field(default_factory=list)
    chunks: list[tuple[int, Tensor]] = field(default_factory=list)  # (first row, rows)
    hi: int = 0
    capacity: int = 0  # rows kept between steps in steady state: max over users of lag + radius
    keep: Tensor | None = None
    gemm: rowgemm.RowGemm | None = None  # a dense 1x1 convolution's matrix form
    parts: list[_Node] = field(default_factory=list)  # its input parts, in channel order
    # a contiguous line buffer (gemm nodes read with a halo): rows [base, base + its height);
    # the held rows [chunks[0][0], hi) are one view of it, so a halo read copies nothing
    buf: Tensor | None = None
    base: int = 0
    pool: _Pool | None = None  # where the line buffer comes from and goes back to

    def pieces(self, a: int, b: int) -> list[tuple[int, Tensor]]:
        """Rows [a, b) (inside the frame) as views, one per chunk they span: (first row, rows)."""
        out = []
        for r0, t in self.chunks:
            lo, hi = max(a, r0), min(b, r0 + t.shape[2])
            if lo < hi:
                out.append((lo, t[:, :, lo - r0 : hi - r0]))
        covered = sum(t.shape[2] for _, t in out)
        assert out and out[0][0] == a and covered == b - a, (self.name, a, b)
        return out

    def reserve(self, like: Tensor, channels: int, k: int, rows: int) -> Tensor:
        """A view of this node's line buffer for its next ``k`` rows [hi, hi + k), to compute
        into (``commit`` then makes them held).  The buffer, from the forward's pool, holds
        ``capacity + rows`` rows, one strip more than are kept between steps (batch, width and
        dtype as ``like``'s, ``channels`` channels), the held rows (a halo: a few) at its top."""
        n, _, _, width = like.shape
        lo = self.chunks[0][0] if self.chunks else self.hi
        held = self.hi - lo
        if self.buf is None or held + k > self.buf.shape[2]:
            assert self.pool is not None, self.name
            buf = self.pool.take((n, channels, max(self.capacity + rows, held + k), width), like)
            if held:
                buf[:, :, :held].copy_(self.rows(lo, self.hi, self.hi))
            if self.buf is not None:
                self.pool.give(self.buf)
            self.buf, self.base = buf, lo
        elif self.hi + k - self.base > self.buf.shape[2]:  # move the held rows to the top
            rest = self.buf[:, :, lo - self.base : self.hi - self.base]
            if lo - self.base < held:  # source and destination overlap
                rest = rest.clone()
            self.buf[:, :, :held].copy_(rest)
            self.base = lo
        if self.chunks:
            self.chunks = [(lo, self.buf[:, :, lo - self.base : self.hi - self.base])]
        return self.buf[:, :, self.hi - self.base : self.hi - self.base + k]

    def commit(self, k: int) -> None:
        """The ``k`` rows written into ``reserve``'s view are now held."""
        lo = self.chunks[0][0] if self.chunks else self.hi
        self.hi += k
        assert self.buf is not None
        self.chunks = [(lo, self.buf[:, :, lo - self.base : self.hi - self.base])]

    def release(self) -> None:
        """Return the line buffer to the pool once no held rows are in it (they are in
        ``keep``, or none are held)."""
        if self.buf is None or self.pool is None:
            return
        mine = self.buf.untyped_storage().data_ptr()
        if all(t.untyped_storage().data_ptr() != mine for _, t in self.chunks):
            self.pool.give(self.buf)
            self.buf = None

    def rows(self, a: int, b: int, height: int) -> Tensor:
        """Rows [a, b) of this node's output; rows outside [0, height) are zeros."""
        a0, b0 = max(a, 0), min(b, height)
        assert self.chunks and self.chunks[0][0] <= a0 and b0 <= self.hi, (self.name, a, b)
        pieces = []
        for r0, t in self.chunks:
            r1 = r0 + t.shape[2]
            if r1 > a0 and r0 < b0:
                pieces.append(t[:, :, max(a0, r0) - r0 : min(b0, r1) - r0])
        fmt = _format(pieces[0])
        if a0 > a or b > b0:  # outside the frame: the zero rows of the convolution's padding
            shape = list(pieces[0].shape)
            pad = [(0, a0 - a), (len(pieces), b - b0)]
            for at, n in reversed(pad):
                if n:
                    shape[2] = n
                    pieces.insert(at, pieces[0].new_zeros(shape).contiguous(memory_format=fmt))
        if len(pieces) == 1:
            part = pieces[0]
        else:
            part = torch.cat(pieces, 2)
        if part.shape[0] > 1:  # a row slice of a batch is strided; the kernels want it dense
            part = part.contiguous(memory_format=fmt)
        return part

    def append(self, new: Tensor) -> None:
        self.chunks.append((self.hi, new))
        self.hi += new.shape[2]

    def trim(self) -> None:
        """Drop the rows no consumer will read again (a consumer next reads from its own
        frontier minus its padding).  The few rows still needed (a convolution's halo, a skip
        connection's lag) are copied into ``keep``, one buffer per node for the whole forward:
        a fresh small copy each step would pin the freed strips around it in the heap, and the
        process's resident memory would grow far beyond the rows actually held."""
        keep = min((u.hi - u.radius for u in self.users), default=self.hi)
        while self.chunks and self.chunks[0][0] + self.chunks[0][1].shape[2] <= keep:
            self.chunks.pop(0)
        if not self.chunks or keep <= self.chunks[0][0]:
            self.release()
            return
        left = self.hi - keep
        if left > self.capacity:  # filling or flushing: more rows are pending than in steady state
            r0, t = self.chunks[0]
            self.chunks[0] = (keep, t[:, :, keep - r0 :])
            return
        rows = self.rows(keep, self.hi, self.hi)
        if self.keep is None:
            shape = list(rows.shape)
            shape[2] = self.capacity
            self.keep = rows.new_empty(shape).contiguous(memory_format=_format(rows))
        if self.keep.data_ptr() == rows.data_ptr():  # already there
            self.chunks = [(keep, rows)]
            return
        mine = self.keep.untyped_storage().data_ptr()
        if any(t.untyped_storage().data_ptr() == mine for _, t in self.chunks):
            rows = rows.clone()  # the source overlaps the buffer it is copied into
        self.keep[:, :, :left].copy_(rows)
        self.chunks = [(keep, self.keep[:, :, :left])]
        self.release()


class StreamedModel(nn.Module):
    """``model`` (eval mode) run over N x C x H x W frames in strips of ``rows`` rows; same
    output as ``model(x)`` up to float rounding (see the module docstring).  Frames narrower
    than ``min_width`` pixels run whole (``model(x)``): each strip's layer calls then do too
    little work for their fixed cost (see :data:`AUTO_MIN_WIDTH`).

    Raises :class:`NotStreamable` at construction for a network outside the streamable ops."""

    def __init__(
        self,
        model: nn.Module,
        rows: int = DEFAULT_STREAM_ROWS,
        min_width: int = 0,
        gemm: bool = True,
    ):
        super().__init__()
        if rows < 1:
            raise ValueError(f"rows must be >= 1, got {rows}")
        self.rows = rows
        self.min_width = min_width
        self.gemm = gemm  # dense 1x1 convolutions as matrix products where they apply
        self.peak_rows = 0  # rows held by all line buffers together, at most, in the last forward
        # bytes of those buffers (held chunks, halo keeps, pooled line buffers) between strips,
        # at most, in the last forward: the stream's own working set, without the input and
        # output frames and a strip's temporaries
        self.peak_bytes = 0
        # called after each strip with (rows of the output done, rows in all): progress within a
        # frame (enhance.inference.frame.enhance_image's ``progress``); None = nobody asks
        self.on_rows: Callable[[int, int], None] | None = None
        self.model = model.eval()
        try:
            graph = _Tracer().trace(self.model, concrete_args=_defaults(self.model.forward))
        except Exception as e:  # fx raises TraceError, TypeError, ... on data-dependent Python
            raise NotStreamable(
                f"{type(model).__name__}: cannot be traced ({type(e).__name__}: {e})"
            ) from e
        graph = fx.GraphModule(self.model, graph).graph  # owned, for the purity check
        for node in reversed(graph.nodes):  # the guards fx adds for the fixed keyword arguments
            if getattr(node.target, "__name__", "") in ("_assert", "_assert_is_none"):
                graph.erase_node(node)
        modules = dict(self.model.named_modules())
        for node in list(graph.nodes):  # deploy's Identity stand-ins for folded BN / ReLU
            if node.op == "call_module" and isinstance(modules.get(node.target), nn.Identity):
                node.replace_all_uses_with(node.args[0])
                graph.erase_node(node)
        graph.eliminate_dead_code()
        self._plan = self._compile(graph, modules)

    def _compile(
        self, graph: fx.Graph, modules: dict[str, nn.Module]
    ) -> tuple[list[_Step], fx.Node]:
        """The graph's nodes in order as (node, vertical padding, the callable on rows, the
        module where it may have a matrix form: a 1x1 convolution), and the output node;
        ``modules``: the model's, by qualified name."""
        plan: list[_Step] = []
        out = None
        for node in graph.nodes:
            if node.op == "placeholder":
                if plan and node.users:
                    raise NotStreamable("the network takes more than one tensor input")
                if not plan:
                    plan.append((node, 0, None, None))  # later ones: keyword arguments held fixed
            elif node.op == "call_module":
                m = modules[node.target]
                if isinstance(m, (nn.Conv2d, FusedConv2d)):
                    radius, flat = _conv_radius(m, node.target)
                    plan.append((node, radius, flat, m if radius == 0 else None))
                elif isinstance(m, _POINTWISE_MODULES):
                    if isinstance(m, nn.BatchNorm2d) and not m.track_running_stats:
                        raise NotStreamable(f"{node.target}: BatchNorm without running statistics")
                    gemm_of = m if isinstance(m, ConcatConv2d) else None
                    plan.append((node, 0, _not_inplace(m), gemm_of))
                else:
                    raise NotStreamable(f"{node.target}: {type(m).__name__} is not streamable")
            elif node.op == "call_function":
                if node.target is getattr:
                    raise NotStreamable(
                        f"{node.name}: reads .{node.args[1]} of a tensor (a property of the "
                        "whole frame, e.g. its shape or a global mean)"
                    )
                if node.target not in _POINTWISE_FUNCTIONS:
                    raise NotStreamable(f"{node.name}: {node.target} is not streamable")
                if node.target is torch.cat and _cat_dim(node) not in (1, -3):
                    raise NotStreamable(f"{node.name}: a concat along dim {_cat_dim(node)}")
                plan.append((node, 0, node.target, None))
            elif node.op == "call_method":
                if node.target not in _POINTWISE_METHODS:
                    raise NotStreamable(f"{node.name}: .{node.target}() is not streamable")
                plan.append((node, 0, _method(node.target), None))
            elif node.op == "output":
                out = node.args[0]
                if not isinstance(out, fx.Node):
                    raise NotStreamable("the network must return one tensor")
            else:
                raise NotStreamable(f"{node.name}: {node.op} {node.target} is not streamable")
        if out is None:
            raise NotStreamable("the traced graph has no output")
        return plan, out

    def _nodes(self, gemm: bool = False) -> tuple[list[_Node], _Node]:
        """Fresh run-time nodes (buffers empty) for one forward; ``gemm``: with the matrix
        forms of the 1x1 convolutions (``enhance.inference.rowgemm``)."""
        plan, out = self._plan
        made: dict[fx.Node, _Node] = {}
        for node, radius, fn, module in plan:
            inputs = [made[a] for a in node.all_input_nodes]
            n = _Node(node.name, fn, node.args, dict(node.kwargs), inputs, radius)
            n.lag = max((i.lag for i in inputs), default=0) + radius
            for i in inputs:
                i.users.append(n)
            arg = node.args[0] if node.args else None
            parts = arg if isinstance(arg, (list, tuple)) else [arg]
            if gemm and module is not None and all(isinstance(a, fx.Node) for a in parts):
                n.gemm = rowgemm.row_gemm_of(module)
                n.parts = [made[a] for a in parts]
                if n.gemm is not None and len(n.gemm.weights) != len(n.parts):
                    n.gemm = None
            made[node] = n
        for n in made.values():
            n.capacity = max((u.lag - n.lag + u.radius for u in n.users), default=0)
        sink = made[out]
        if sink.users:
            raise NotStreamable("the output node is also read inside the network")
        return list(made.values()), sink

    def extra_repr(self) -> str:
        return f"rows={self.rows}, gemm={self.gemm}"

    @torch.no_grad()
    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4:
            raise ValueError(f"expected N x C x H x W, got shape {tuple(x.shape)}")
        if x.shape[3] < self.min_width:
            return self.model(x)
        height = x.shape[2]
        nodes, sink = self._nodes(gemm=self.gemm and rowgemm.applies(x))
        buffered = {n for n in nodes if n.gemm is not None and any(u.radius for u in n.users)}
        pool = _Pool()
        for n in buffered:
            n.pool = pool
        result: Tensor | None = None
        self.peak_rows = self.peak_bytes = 0
        try:
            depth = max(n.lag for n in nodes)
            # the input frontier moves on past the last row until the deepest node is done, so
            # the frame's end drains in strips too, never as one deep block of rows
            for top in range(self.rows, height + depth + self.rows, self.rows):
                for n in nodes:
                    target = max(0, min(height, top - n.lag))
                    if target <= n.hi:
                        continue
                    a, b = n.hi, target
                    if n.call is None:
                        new = x[:, :, a:b]
                    elif n.gemm is not None:
                        pieces = [i.pieces(a, b) for i in n.parts]
                        like = pieces[0][0][1]
                        if n in buffered:
                            new = n.reserve(like, n.gemm.cout, b - a, self.rows)
                        else:
                            shape = (like.shape[0], n.gemm.cout, b - a, like.shape[3])
                            new = _empty_channels_last(shape, like)
                        rowgemm.run_into(n.gemm, new, pieces, a)
                    else:
                        strips = {i: i.rows(a - n.radius, b + n.radius, height) for i in n.inputs}
                        new = _run(n, strips)
                        if new.shape[2] != b - a:
                            raise NotStreamable(
                                f"{n.name}: gave {new.shape[2]} rows for {b - a} (not row-local)"
                            )
                    if n in buffered:
                        n.commit(b - a)
                    else:
                        n.append(_unaliased(new, n.inputs))
                    for i in n.inputs:  # free what no consumer reads again, as soon as it can
                        i.trim()
                    if n is sink:
                        if result is None:
                            result = new.new_empty((*new.shape[:2], height, new.shape[3]))
                            result = result.contiguous(memory_format=_format(new))
                        result[:, :, a:b] = new
                sink.chunks.clear()  # its rows are in the result
                held = sum(t.shape[2] for n in nodes for _, t in n.chunks)
                self.peak_rows = max(self.peak_rows, held)
                self.peak_bytes = max(self.peak_bytes, _buffer_bytes(nodes, pool, x))
                if self.on_rows is not None:
                    self.on_rows(min(height, sink.hi), height)
        finally:  # the nodes reference each other (users / inputs): break the cycles, so that
            # their rows and the pool's buffers are freed now, not whenever the cyclic garbage
            # collector next runs.  Left to it, ours71's ~45 MB per 1024 x 256 frame piled up:
            # RSS 555 MB after the first frame, 1129 MB after the 14th
            for n in nodes:
                n.chunks.clear()
                n.users.clear()
                n.inputs.clear()
                n.parts.clear()
                n.keep = n.buf = n.pool = None
            pool.free.clear()
        assert result is not None
        return result


def _buffer_bytes(nodes: list[_Node], pool: _Pool, frame: Tensor) -> int:
    """Bytes of the distinct storages the line buffers hold (chunks, keeps, pooled buffers),
    leaving out the input ``frame`` (the input node's chunks are views of it)."""
    held = [t for n in nodes for _, t in n.chunks]
    held += [t for n in nodes for t in (n.keep, n.buf) if t is not None]
    held += [t for free in pool.free.values() for t in free]
    storages = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in held}
    storages.pop(frame.untyped_storage().data_ptr(), None)
    return sum(storages.values())


def _empty_channels_last(shape: tuple[int, ...], like: Tensor) -> Tensor:
    return torch.empty(
        shape, dtype=like.dtype, device=like.device, memory_format=torch.channels_last
    )


def _unaliased(new: Tensor, inputs: list[_Node]) -> Tensor:
    """``new``, or a copy where it shares memory with an input's line buffer (an op that returns
    its input, e.g. ``.contiguous()``): the buffer's rows move, a view of them would too."""
    mine = new.untyped_storage().data_ptr()
    for i in inputs:
        if i.buf is not None and i.buf.untyped_storage().data_ptr() == mine:
            return new.clone()
    return new


def _defaults(fn) -> dict:
    """Every parameter of ``fn`` after the first, at its default (fixed while tracing)."""
    params = list(inspect.signature(fn).parameters.values())[1:]
    return {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}


def _run(n: _Node, strips: dict[_Node, Tensor]) -> Tensor:
    lookup = {i.name: s for i, s in strips.items()}

    def sub(a):
        return lookup[a.name] if isinstance(a, fx.Node) else a

    args = fx.node.map_aggregate(n.args, sub)
    kwargs = fx.node.map_aggregate(n.kwargs, sub)
    return n.call(*args, **kwargs)


def _method(name: str):
    def call(self, *args, **kwargs):
        return getattr(self, name)(*args, **kwargs)

    return call


def _not_inplace(m: nn.Module) -> nn.Module:
    """``m``, or a copy computing out of place (a strip may be a view of a shared buffer)."""
    if getattr(m, "inplace", False):
        m = copy.copy(m)
        m.inplace = False
    return m


def _cat_dim(node: fx.Node) -> int:
    return node.kwargs.get("dim", node.args[1] if len(node.args) > 1 else 0)


def _format(t: Tensor) -> torch.memory_format:
    return (
        torch.channels_last
        if t.is_contiguous(memory_format=torch.channels_last)
        else torch.contiguous_format
    )


def stream_for(
    model: nn.Module, device: torch.device, rows: int | None = None
) -> tuple[nn.Module, bool, str]:
    """(the model to run, whether it streams, why not where asked) for inference on ``device``.

    ``rows``: strip height; 0 = whole frames; None = automatic: :data:`DEFAULT_STREAM_ROWS` on
    the CPU for frames at least :data:`AUTO_MIN_WIDTH` pixels wide, whole frames elsewhere.  A
    network that does not stream runs whole, with the reason as the note."""
    if rows is not None and rows < 0:
        raise ValueError(f"stream_rows must be >= 0, got {rows}")
    min_width = 0
    if rows is None:
        rows = DEFAULT_STREAM_ROWS if device.type == "cpu" else 0
        min_width = AUTO_MIN_WIDTH
    if not rows:
        return model, False, ""
    try:
        return StreamedModel(model, rows, min_width), True, ""
    except NotStreamable as e:
        return model, False, f"whole frames: {e}"
