"""Model loading and inference: the Python face of the C library.

The binding is thin: arguments are checked here, the work (resizing, the network, the head) is
done in C with the GIL released (cffi releases it around every call).
"""

from __future__ import annotations

import os
import threading
import warnings
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ._pydnet import ffi, lib
from .constants import CONVS, ISAS, MAX_FRAME_SIDE, MAX_INPUT_SIDE
from .errors import InvalidInputError, UntrainedModelWarning, error_for_status
from .plans import MEASURE, measure_plan, plan_cache_path, read_cached, write_cached
from .weights import OUTPUTS, PADDINGS, RESIZES, read_weights_file, size_pair


class RelativeDepth(np.ndarray):
    """What a model whose output is "relative_depth" (a conv head: mobile PyDNet++) returns: a
    float32 HxW array like any other, marked so that disparity_to_depth can refuse it. Larger is
    farther; the values have no unit (a depth up to an unknown scale and shift)."""


@dataclass(frozen=True)
class ModelInfo:
    """The architecture descriptor of a loaded model (docs/weights-format.md)."""

    format_version: int
    num_levels: int
    encoder_channels: tuple[int, ...]
    decoder_channels: tuple[int, ...]
    upsampler_channels: int
    padding: str
    resize: str
    leaky_alpha: float
    output_scale: float
    input_size: tuple[int, int]
    untrained: bool
    head: str  # "sigmoid" (PyD-Net), "relu" (PyDNet2) or "conv" (mobile PyDNet++), see Descriptor
    tensor_count: int
    parameter_count: int
    output_levels: int  # levels 1..output_levels can be run

    @property
    def output(self) -> str:
        """What infer returns: "disparity" (a fraction of the image width, larger is nearer) or
        "relative_depth" (larger is farther, no unit: a depth up to an unknown scale)."""
        return OUTPUTS[self.head]

    @property
    def size_multiple(self) -> int:
        """Network input sizes must be multiples of this (2 ** num_levels)."""
        return 1 << self.num_levels

    @property
    def output_bound(self) -> float | None:
        """The largest value the output can take: output_scale for a sigmoid head; None for
        the relu and conv heads, whose outputs are unbounded."""
        return self.output_scale if self.head == "sigmoid" else None


def _raise_for(status: int, error: Any) -> None:
    if status != lib.PYDNET_OK:
        name = ffi.string(lib.pydnet_status_string(status)).decode()
        message = ffi.string(error.message).decode(errors="replace")
        raise error_for_status(name, message)


def _check_threads(threads: Any) -> int:
    """0 (all cores) for None, else a positive int."""
    if threads is None:
        return 0
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InvalidInputError(f"threads must be a positive integer or None, got {threads!r}")
    if threads > 1024:
        raise InvalidInputError(f"threads must be at most 1024, got {threads}")
    return int(threads)


def _check_choice(what: str, value: Any, names: tuple[str, ...]) -> int:
    """The C enum value of the name `value` among `names` (isa or conv); None means the
    environment variable $PYDNET_<WHAT>, else "auto"."""
    if value is None:
        value = os.environ.get(f"PYDNET_{what.upper()}") or "auto"
    if not isinstance(value, str) or value.lower() not in names:
        raise InvalidInputError(f"{what} must be one of {', '.join(names)}, got {value!r}")
    return names.index(value.lower())


def _as_rgb_float(img: Any, channels: str) -> np.ndarray:
    """img as a C-contiguous float32 HxWx3 RGB array in [0, 1], refusing anything doubtful."""
    if channels not in ("rgb", "bgr"):
        raise InvalidInputError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
    if not isinstance(img, np.ndarray):
        raise InvalidInputError(
            f"img must be a numpy array (HxWx3), got {type(img).__name__}; use np.asarray first"
        )
    _refuse_masked(img, "img")
    if img.ndim != 3 or img.shape[2] != 3:
        raise InvalidInputError(
            f"img must have shape (height, width, 3), got {img.shape}; "
            "convert grayscale or RGBA images to RGB first"
        )
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InvalidInputError(f"img is empty: shape {img.shape}")
    if img.shape[0] > MAX_FRAME_SIDE or img.shape[1] > MAX_FRAME_SIDE:
        raise InvalidInputError(
            f"img is {img.shape[0]}x{img.shape[1]}; at most {MAX_FRAME_SIDE} a side"
        )
    if img.dtype == np.uint8:
        x = img.astype(np.float32) * np.float32(1.0 / 255.0)
    elif img.dtype.kind == "f" and img.dtype.itemsize in (2, 4, 8):  # either byte order
        if not np.isfinite(img).all():
            raise InvalidInputError("img has NaN or infinite values")
        lo, hi = float(img.min()), float(img.max())
        if lo < 0.0 or hi > 1.0:
            raise InvalidInputError(
                f"float images must lie in [0, 1], got values in [{lo:g}, {hi:g}]; "
                "divide 0..255 data by 255 or pass it as uint8"
            )
        x = img.astype(np.float32)
    else:
        raise InvalidInputError(
            f"img dtype must be uint8 (0..255) or float16/32/64 (0..1), got {img.dtype}"
            f"{' (big-endian)' if img.dtype.byteorder == '>' else ''}"
        )
    if channels == "bgr":
        x = x[:, :, ::-1]
    return np.ascontiguousarray(x, dtype=np.float32)


def _refuse_masked(array: np.ndarray, what: str) -> None:
    if isinstance(array, np.ma.MaskedArray):
        raise InvalidInputError(
            f"{what} is a masked array: the network reads every pixel, masked or not; pass "
            f"{what}.filled(value) to choose what the masked pixels hold"
        )


def _frame(img: Any, channels: str) -> tuple[Any, Any]:
    """A pydnet_frame for img, and the objects that must stay alive while C reads it. 8-bit
    images go to C as they are (row padding allowed; C normalises and reorders BGR); float
    images are checked, made float32 RGB, and passed as such."""
    if (
        isinstance(img, np.ndarray)
        and img.dtype == np.uint8
        and not isinstance(img, np.ma.MaskedArray)
        and channels in ("rgb", "bgr")
        and img.ndim == 3
        and img.shape[2] == 3
        and 0 < img.shape[0] <= MAX_FRAME_SIDE
        and 0 < img.shape[1] <= MAX_FRAME_SIDE
    ):
        if img.strides[1:] != (3, 1) or img.strides[0] < 3 * img.shape[1]:
            img = np.ascontiguousarray(img)
        fmt = lib.PYDNET_FORMAT_BGR_U8 if channels == "bgr" else lib.PYDNET_FORMAT_RGB_U8
        row_stride = img.strides[0]
        # the buffer spans from the first pixel to the end of the last row's pixels
        span = row_stride * (img.shape[0] - 1) + 3 * img.shape[1]
        base = np.lib.stride_tricks.as_strided(img, shape=(span,), strides=(1,), writeable=False)
        data = ffi.from_buffer("uint8_t[]", base)
    else:
        img = _as_rgb_float(img, channels)
        fmt, row_stride = lib.PYDNET_FORMAT_RGB_F32, img.strides[0]
        data = ffi.from_buffer("float[]", img)
    frame = ffi.new("pydnet_frame *")
    frame.data = data
    frame.height, frame.width = img.shape[0], img.shape[1]
    frame.row_stride = row_stride
    frame.format = fmt
    return frame, (img, data)


def _check_level(level: Any, info: ModelInfo) -> int:
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
        raise InvalidInputError(f"level must be an integer 1..{info.output_levels}, got {level!r}")
    if not 1 <= level <= info.num_levels:
        raise InvalidInputError(
            f"level {level} is out of range; this model has 1..{info.num_levels}"
        )
    if level > info.output_levels:
        raise InvalidInputError(
            f"level {level} has no output in this model: only levels 1..{info.output_levels} do "
            "(its file holds their heads alone)"
        )
    return int(level)


class Model:
    """A loaded PyD-Net. Thread-safe: concurrent infer() calls each get their own workspace."""

    def __init__(self, handle: Any, source: str) -> None:
        # Use load() or load_bytes(); this takes ownership of a pydnet_model*.
        self._handle = ffi.gc(handle, lib.pydnet_free)
        self._source = source
        self._lock = threading.Lock()
        self._free_workspaces: list[Any] = []
        info = ffi.new("pydnet_info *")
        lib.pydnet_get_info(self._handle, info)
        self.info = ModelInfo(
            format_version=info.format_version,
            num_levels=info.num_levels,
            encoder_channels=tuple(info.encoder_channels[i] for i in range(info.num_levels)),
            decoder_channels=tuple(info.decoder_channels),
            upsampler_channels=info.upsampler_channels,
            padding=PADDINGS[info.padding],
            resize=RESIZES[info.resize],
            leaky_alpha=float(info.leaky_alpha),
            output_scale=float(info.output_scale),
            input_size=(info.input_height, info.input_width),
            untrained=bool(info.flags & lib.PYDNET_FLAG_UNTRAINED),
            head="relu"
            if info.flags & lib.PYDNET_FLAG_RELU_HEAD
            else "conv"
            if info.flags & lib.PYDNET_FLAG_CONV_HEAD
            else "sigmoid",
            tensor_count=info.tensor_count,
            parameter_count=info.parameter_count,
            output_levels=info.output_levels,
        )
        self.threads = int(lib.pydnet_get_threads(self._handle))
        self.isa = ffi.string(lib.pydnet_isa_name(lib.pydnet_get_isa(self._handle))).decode()
        self.conv = CONVS[lib.pydnet_get_conv(self._handle)]

    @property
    def plan(self) -> str:
        """The algorithm of every 3x3 convolution layer, and the band of every chain that a plan
        set, as a plan string: load(..., plan=...) takes it back."""
        buffer = ffi.new("char[]", lib.PYDNET_PLAN_SIZE)
        lib.pydnet_get_plan(self._handle, buffer, lib.PYDNET_PLAN_SIZE)
        return ffi.string(buffer).decode()

    def __repr__(self) -> str:
        i = self.info
        return (
            f"<pydnet_engine.Model {self._source!r}: {i.num_levels} levels, "
            f"{i.parameter_count} parameters, padding={i.padding}, resize={i.resize}, "
            f"head={i.head} ({i.output}), input {i.input_size[0]}x{i.input_size[1]}, "
            f"threads={self.threads}, "
            f"isa={self.isa}, conv={self.conv}"
            f"{', UNTRAINED' if i.untrained else ''}>"
        )

    # -- workspaces: one per concurrent call, kept for reuse so the steady state allocates nothing
    def _acquire(self) -> Any:
        with self._lock:
            if self._free_workspaces:
                return self._free_workspaces.pop()
        out = ffi.new("pydnet_workspace **")
        error = ffi.new("pydnet_error *")
        _raise_for(lib.pydnet_workspace_create(self._handle, out, error), error)
        return ffi.gc(out[0], lib.pydnet_workspace_free)

    def _release(self, workspace: Any) -> None:
        with self._lock:
            self._free_workspaces.append(workspace)

    def network_size(self, size: Any = None) -> tuple[int, int]:
        """The network input size for `size` (None: the model's nominal size), validated."""
        if size is None:
            return self.info.input_size
        m = self.info.size_multiple
        pair = size_pair(size)
        if pair is None:
            raise InvalidInputError(
                f"size must be a (height, width) pair of integers, got {size!r}"
            )
        h, w = pair
        if h <= 0 or w <= 0 or h % m or w % m or h > MAX_INPUT_SIDE or w > MAX_INPUT_SIDE:
            raise InvalidInputError(
                f"size {h}x{w}: height and width must be positive multiples of {m}, "
                f"at most {MAX_INPUT_SIDE}"
            )
        return h, w

    def prepare(self, img: Any, *, size: Any = None, channels: str = "rgb") -> np.ndarray:
        """The network input for img: float32 RGB in [0, 1] at the network size, resized with the
        model's resize convention (an image already at that size is used as is)."""
        x = _as_rgb_float(img, channels)
        h, w = self.network_size(size)
        if x.shape[:2] == (h, w):
            return x
        out = np.empty((h, w, 3), dtype=np.float32)
        error = ffi.new("pydnet_error *")
        status = lib.pydnet_resize_image(
            ffi.from_buffer("float[]", x),
            x.shape[0],
            x.shape[1],
            3,
            ffi.from_buffer("float[]", out, require_writable=True),
            h,
            w,
            RESIZES.index(self.info.resize),
            self.threads,
            error,
        )
        _raise_for(status, error)
        return out

    def infer(
        self,
        img: Any,
        level: int = 1,
        *,
        size: Any = None,
        channels: str = "rgb",
    ) -> np.ndarray:
        """The disparity of img (HxWx3, uint8 0..255 or float 0..1) at `level`, as a float32
        HxW array at the image's own size. See pydnet_engine.infer."""
        level = _check_level(level, self.info)
        h, w = self.network_size(size)
        frame, keep = _frame(img, channels)
        out = np.empty(img.shape[:2], dtype=np.float32)
        error = ffi.new("pydnet_error *")
        workspace = self._acquire()
        try:
            status = lib.pydnet_infer_frame(
                self._handle, workspace, frame, h, w, level,
                ffi.from_buffer("float[]", out, require_writable=True), out.shape[0],
                out.shape[1], error,
            )  # fmt: skip
        finally:
            self._release(workspace)
        del keep
        _raise_for(status, error)
        return self._marked(out)

    def _marked(self, out: np.ndarray) -> np.ndarray:
        """The output, as a RelativeDepth view when that is what it is."""
        return out.view(RelativeDepth) if self.info.output == "relative_depth" else out

    def stream(
        self,
        frames: Any,
        level: int = 1,
        latest_only: bool = False,
        *,
        size: Any = None,
        channels: str = "rgb",
    ) -> Any:
        """``(frame, disparity)`` pairs for an iterable of frames, pipelined (frames are read
        and results taken while the network runs). With latest_only (live sources), frames that
        arrive while the network is busy are dropped, all but the newest, so the latency stays
        one inference; otherwise every frame is processed once, in order. See
        pydnet_engine.stream.Pipeline (``close()``, ``dropped``)."""
        from .stream import Pipeline

        # Checked here, before any frame is read.
        level = _check_level(level, self.info)
        size = self.network_size(size)
        return Pipeline(
            frames,
            lambda frame: self.infer(frame, level, size=size, channels=channels),
            latest_only=latest_only,
        )

    def run_network(
        self, x: np.ndarray, level: int = 1, out_size: tuple[int, int] | None = None
    ) -> np.ndarray:
        """The network alone on an already prepared input (float32 HxWx3 at a valid network
        size); the disparity is resized to out_size, a (height, width) pair of integers from 1
        to MAX_FRAME_SIDE (default: the input size)."""
        level = _check_level(level, self.info)
        x = self._check_network_input(x)
        if out_size is None:
            out_size = (x.shape[0], x.shape[1])
        pair = size_pair(out_size)
        if pair is None or not all(0 < s <= MAX_FRAME_SIDE for s in pair):
            raise InvalidInputError(
                f"out_size must be a (height, width) pair of integers 1..{MAX_FRAME_SIDE}, got "
                f"{out_size!r}"
            )
        return self._marked(self._run(x, level, pair))

    def layers(self, x: np.ndarray, level: int = 1) -> dict[str, np.ndarray]:
        """Every layer's output (HxWxC float32 copies) on a prepared input, in execution order,
        named as in the checkpoint ('pyramid.conv1a', 'L6.estimator.disp3', 'L6.upsampler',
        'L1.disparity'). For checking against a reference."""
        level = _check_level(level, self.info)
        x = self._check_network_input(x)
        collected: dict[str, np.ndarray] = {}
        self._run(x, level, (x.shape[0], x.shape[1]), collected.__setitem__)
        return collected

    def profile(self, x: np.ndarray, level: int = 1, repeats: int = 20) -> dict[str, Any]:
        """Per-layer timing measured by the C library (pydnet_profile) on a prepared input:
        {"layers": [{name, kernel, shape, macs, mean_ms}, ...], "total_ms": the time of whole
        inferences, alternating with the profiled ones}. The first row, "pass", is the pass
        outside its layers (checks, plan, between layers); layer times run from barrier to
        barrier, all threads included. Every time is a mean over the middle half of the rounds
        (a profiled pass and a whole one each) ranked by their time, so the rows add up to the
        profiled passes' time."""
        level = _check_level(level, self.info)
        x = self._check_network_input(x)
        if (
            isinstance(repeats, bool)
            or not isinstance(repeats, (int, np.integer))
            or not 1 <= repeats <= 100000
        ):
            raise InvalidInputError(f"repeats must be an integer 1..100000, got {repeats!r}")
        max_rows = 64
        rows = ffi.new("pydnet_layer_profile[]", max_rows)
        count = ffi.new("int32_t *")
        total = ffi.new("double *")
        error = ffi.new("pydnet_error *")
        workspace = self._acquire()
        try:
            status = lib.pydnet_profile(
                self._handle, workspace, ffi.from_buffer("float[]", x), x.shape[0], x.shape[1],
                level, repeats, rows, max_rows, count, total, error,
            )  # fmt: skip
        finally:
            self._release(workspace)
        _raise_for(status, error)
        layers = [
            {
                "name": ffi.string(r.name).decode(),
                "kernel": ffi.string(r.kernel).decode(),
                "shape": (r.height, r.width, r.channels),
                "macs": int(r.macs),
                "mean_ms": float(r.mean_ms),
            }
            for r in rows[0 : min(count[0], max_rows)]
        ]
        return {"layers": layers, "total_ms": float(total[0])}

    def _check_network_input(self, x: Any) -> np.ndarray:
        if (
            not isinstance(x, np.ndarray)
            or x.dtype.kind != "f"
            or x.dtype.itemsize != 4
            or x.ndim != 3
            or x.shape[2] != 3
        ):
            raise InvalidInputError("the network input must be a float32 HxWx3 array")
        _refuse_masked(x, "the network input")
        self.network_size(x.shape[:2])
        # native byte order; NaN and infinity are refused by the C library
        return np.ascontiguousarray(x, dtype=np.float32)

    def _run(
        self,
        x: np.ndarray,
        level: int,
        out_size: tuple[int, int],
        sink: Callable[[str, np.ndarray], None] | None = None,
    ) -> np.ndarray:
        oh, ow = int(out_size[0]), int(out_size[1])
        out = np.empty((oh, ow), dtype=np.float32)
        error = ffi.new("pydnet_error *")
        workspace = self._acquire()
        try:
            args = (
                self._handle,
                workspace,
                ffi.from_buffer("float[]", x),
                x.shape[0],
                x.shape[1],
                level,
                ffi.from_buffer("float[]", out, require_writable=True),
                oh,
                ow,
            )
            if sink is None:
                status = lib.pydnet_infer(*args, error)
            else:
                handle = ffi.new_handle(sink)
                status = lib.pydnet_infer_with_hook(*args, lib._pydnet_layer_hook, handle, error)
        finally:
            self._release(workspace)
        _raise_for(status, error)
        return out


@ffi.def_extern()
def _pydnet_layer_hook(user_data: Any, view: Any) -> None:
    sink = ffi.from_handle(user_data)
    h, w, c, stride = view.height, view.width, view.channels, view.pixel_stride
    count = (h * w - 1) * stride + c
    flat = np.frombuffer(ffi.buffer(view.data, count * 4), dtype=np.float32)
    strided = np.lib.stride_tricks.as_strided(
        flat, shape=(h, w, c), strides=(w * stride * 4, stride * 4, 4), writeable=False
    )
    sink(ffi.string(view.name).decode(), strided.copy())


def _finish_load(status: int, out: Any, error: Any, source: str) -> Model:
    _raise_for(status, error)
    model = Model(out[0], source)
    if model.info.untrained:
        warnings.warn(
            f"{source} is an UNTRAINED model (random weights): its depth maps are meaningless. "
            "For the authors' trained model, one command: python -m pydnet_engine download "
            "pydnet (then pydnet_engine.load_pretrained('pydnet'), or --model pydnet).",
            UntrainedModelWarning,
            stacklevel=3,
        )
    return model


def _options(threads: Any, isa: Any, conv: Any, plan: Any = None) -> tuple[Any, Any]:
    """The pydnet_options of a load, and the buffer its plan points to (keep it alive)."""
    options = ffi.new("pydnet_options *")
    lib.pydnet_options_init(options)
    options.threads = _check_threads(threads)
    options.isa = _check_choice("isa", isa, ISAS)
    options.conv = _check_choice("conv", conv, CONVS)
    text = None
    if plan is not None:
        if not isinstance(plan, str):
            raise InvalidInputError(
                f"plan must be a str (a Model's .plan, or 'measure'), got {type(plan).__name__}"
            )
        try:
            encoded = plan.encode("ascii")
        except UnicodeEncodeError:
            raise InvalidInputError(
                f"plan {plan[:60]!r} is not ASCII; give a Model's .plan, or 'measure'"
            ) from None
        if b"\0" in encoded or len(encoded) >= lib.PYDNET_PLAN_SIZE:
            raise InvalidInputError(
                f"plan must be under {lib.PYDNET_PLAN_SIZE} characters with no NUL; give a "
                "Model's .plan, or 'measure'"
            )
        text = ffi.new("char[]", encoded)
        options.plan = text
    return options, text


def load(
    path: str | os.PathLike[str],
    threads: int | None = None,
    *,
    isa: str | None = None,
    conv: str | None = None,
    plan: str | None = None,
) -> Model:
    """Loads a weights.bin file (see tools/convert.py). threads: None for all cores. isa: "auto"
    (the best this CPU supports), or force "scalar", "avx2", "avx512" or "neon" (an ISA the CPU
    lacks raises UnsupportedError); None reads $PYDNET_ISA, else "auto". conv: the algorithm of
    the stride-1 convolutions, "auto" (per layer by map size), "im2col", "winograd" (F(6,3) or
    F(4,3) by size), "winograd2", "winograd4" or "winograd6"; None reads $PYDNET_CONV, else
    "auto". plan: per-layer algorithms, overriding conv for the layers it names: a Model's
    .plan, or "measure" for the fastest on this machine (measured once, a few seconds, then
    cached per weights, CPU, isa and threads; see pydnet_engine.plans)."""
    if not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    encoded = os.fsencode(path)
    if b"\0" in encoded:
        raise InvalidInputError(f"path {os.fspath(path)!r} contains a NUL character")
    if plan == MEASURE:
        # read in Python, as the plan's cache key is the bytes; checked as the C loader checks
        data = read_weights_file(path)
        return load_bytes(data, threads, os.fspath(path), isa=isa, conv=conv, plan=plan)
    options, _plan = _options(threads, isa, conv, plan)
    out = ffi.new("pydnet_model **")
    error = ffi.new("pydnet_error *")
    status = lib.pydnet_load_from_file(encoded, options, out, error)
    return _finish_load(status, out, error, os.fspath(path))


def load_bytes(
    data: bytes,
    threads: int | None = None,
    source: str = "<memory>",
    *,
    isa: str | None = None,
    conv: str | None = None,
    plan: str | None = None,
) -> Model:
    """Loads a weights.bin image held in memory; arguments as for load()."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"data must be bytes, got {type(data).__name__}")
    if isinstance(data, memoryview) and not data.c_contiguous:
        data = data.tobytes()  # its bytes in order: what a contiguous view would hold
    if plan == MEASURE:
        # The plan of this machine: cached, else measured and cached. Bad arguments fail here,
        # before any measurement.
        options, _ = _options(threads, isa, conv)
        path = plan_cache_path(bytes(data), options.threads, ISAS[options.isa], (0, 0))
        cached = read_cached(path)
        if cached is not None:
            with_plan, _text = _options(threads, isa, conv, cached)
            status, out, error = _load_memory(data, with_plan)
            # the arguments are valid, so INVALID_ARGUMENT is the plan: a damaged cache file,
            # measured again below and replaced
            if status != lib.PYDNET_ERROR_INVALID_ARGUMENT:
                return _finish_load(status, out, error, source)
        plan = measure_plan(data, options, (0, 0))
        write_cached(path, plan)
    options, _plan = _options(threads, isa, conv, plan)
    status, out, error = _load_memory(data, options)
    return _finish_load(status, out, error, source)


def _load_memory(data: Any, options: Any) -> tuple[int, Any, Any]:
    """pydnet_load_from_memory on `data`: its status, model pointer and error."""
    out = ffi.new("pydnet_model **")
    error = ffi.new("pydnet_error *")
    # Released on return, so no buffer export of `data` outlives the call (not even through a
    # traceback that keeps this frame).
    with ffi.from_buffer(data) as buffer:
        status = lib.pydnet_load_from_memory(buffer, ffi.sizeof(buffer), options, out, error)
    return status, out, error
