#!/usr/bin/env python3
"""Coverage-guided fuzzing of every reader of untrusted files, for CI and for long runs.

    python tools/fuzz.py TARGET [--runs N] [--seconds S] [--work DIR] [-- LIBFUZZER_OPTIONS]

Python targets (atheris, libFuzzer's engine for Python; the package's code is instrumented):
  tf_bundle  a TensorFlow checkpoint: importers/tf_bundle.py reads the index and the shard,
             importers/tensorflow.py maps the variables. An input is a 4-byte little-endian
             index length, the .index file, then the .data shard; each is tried as it is and with
             its table blocks' CRC-32Cs made right, so that mutations reach past the checksums.
  onnx       an .onnx file through importers/onnx.py (onnx.load, the checker, the interpreter).
  tflite     a .tflite file through importers/tflite.py (the flatbuffer, the lowering).
C targets (libFuzzer with ASan + UBSan, built by make -C csrc; needs clang):
  ppm        the CLI's PPM reader (csrc/fuzz/fuzz_ppm.c), checked against a second reading.
  load       the C loader, pydnet_load_from_memory (csrc/fuzz/fuzz_load.c).
  plan       a per-layer plan, pydnet_options.plan (csrc/fuzz/fuzz_plan.c).

Each target starts from a corpus of valid files made here: small PyD-Nets saved by TensorFlow
(checkpoints, and TFLite files from its converter), exported by this package and by
torch.onnx.export, plus the authors' checkpoint indexes in ../shared/fixtures when present.
Only the package's error family (PyDNetError) may come out of a reader; any other exception, and
for an import that succeeds a weights.bin that the C loader refuses, is a finding: the input is
saved as DIR/crash-* and the exit status is 1 (2: a bad argument, or atheris or what a target's
seeds are made with not installed). Without --runs or --seconds a run lasts 30 s.

    python tools/fuzz.py onnx --runs 100000          # a long run: 100,000 executions
    python tools/fuzz.py ppm --runs 1000000
    python tools/fuzz.py tflite -- crash-0123abcd    # replay one input (libFuzzer's options)

The working folder (default csrc/build/fuzz-py/TARGET, C targets csrc/build/fuzz) keeps the
corpus that a run grows, so that the next run starts from it.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
PYTHON_TARGETS = ("tf_bundle", "onnx", "tflite")
C_TARGETS = {"ppm": "fuzz-run-ppm", "load": "fuzz-run", "plan": "fuzz-run-plan"}
DEFAULT_SECONDS = 30


# ------------------------------------------------------------------------------------ seeds


def _small_descriptors() -> dict[str, Any]:
    from pydnet_engine.weights import Descriptor

    small = {
        "num_levels": 2,
        "encoder_channels": (4, 8),
        "decoder_channels": (8, 4, 4, 2),
        "upsampler_channels": 2,
        "input_height": 32,
        "input_width": 64,
    }
    return {
        "sigmoid": Descriptor(**small, padding="tf_same", resize="tf_legacy"),
        "relu": Descriptor(**small, padding="tf_same", resize="tf_legacy", head="relu"),
        "torch": Descriptor(**small),
        "conv": Descriptor(**small, head="conv", output_levels=1),
    }


def _tests_on_path() -> None:
    """The test suite's model builders (tests/tf_models.py, tests/tflite_models.py)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    if str(ROOT / "tests") not in sys.path:
        sys.path.insert(0, str(ROOT / "tests"))


def bundle_input(index: bytes, shard: bytes) -> bytes:
    """A tf_bundle fuzz input: the index's length, the index, the shard."""
    return len(index).to_bytes(4, "little") + index + shard


def _seed_tf_bundle(out: Path) -> None:
    _tests_on_path()
    import tensorflow as tf

    from tf_models import authors_graph

    v1 = tf.compat.v1
    descs = _small_descriptors()
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("sigmoid", "relu"):
            desc = descs[name]
            graph = tf.Graph()
            with graph.as_default():
                v1.set_random_seed(1)
                x = v1.placeholder(tf.float32, [1, None, None, 3])
                out_levels = authors_graph(tf, x, desc)
                step = None
                if name == "relu":  # with Adam's slots and a step counter, as PyDNet2's has
                    step = tf.Variable(0, name="Variable", dtype=tf.int32, trainable=False)
                    loss = tf.add_n([tf.reduce_mean(o) for o in out_levels.values()])
                    step = v1.train.AdamOptimizer(1e-4).minimize(loss, global_step=step)
                saver = v1.train.Saver()
                with v1.Session(graph=graph) as sess:
                    sess.run(v1.global_variables_initializer())
                    if step is not None:
                        sess.run(step, {x: [[[[0.5, 0.5, 0.5]] * 64] * 32]})
                    prefix = saver.save(sess, os.path.join(tmp, name), write_meta_graph=False)
            index = Path(f"{prefix}.index").read_bytes()
            shard = Path(f"{prefix}.data-00000-of-00001").read_bytes()
            (out / f"tf-{name}").write_bytes(bundle_input(index, shard))
    fixtures = ROOT.parent / "shared" / "fixtures"
    for index in sorted(fixtures.glob("*.index")):  # the authors' indexes, without their data
        (out / f"authors-{index.stem}").write_bytes(bundle_input(index.read_bytes(), b""))


def _seed_onnx(out: Path) -> None:
    import warnings

    import torch

    from pydnet_engine import torch_reference as ref
    from pydnet_engine.exporters.onnx import weights_to_onnx
    from pydnet_engine.weights import random_state

    for name, desc in _small_descriptors().items():
        tensors = random_state(desc, seed=len(name))
        for full_size in (True, False):
            model = weights_to_onnx(desc, tensors, full_size=full_size)
            (out / f"export-{name}-{full_size}").write_bytes(model.SerializeToString())
        if name in ("torch", "sigmoid"):
            net = ref.PyDNet.from_descriptor(desc)
            net.load_state_dict({k: torch.from_numpy(v) for k, v in tensors.items()})

            class Level1(torch.nn.Module):  # the level as a constant, not a traced input
                def __init__(self, net: Any) -> None:
                    super().__init__()
                    self.net = net

                def forward(self, x: Any) -> Any:
                    return self.net(x, 1)

            path = out / f"torch-{name}"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation
                torch.onnx.export(
                    Level1(net).eval(), (torch.zeros(1, 3, 32, 64),), str(path),
                    opset_version=17, dynamo=False,
                )  # fmt: skip


def _seed_tflite(out: Path) -> None:
    _tests_on_path()
    import tflite_models

    channels = {"encoder": (4, 4, 8), "decoder": (8, 4, 4, 2)}
    weights = tflite_models.random_weights(seed=1, **channels)
    for name, form in tflite_models.FORMS.items():
        (out / f"tflite-{name}").write_bytes(tflite_models.convert(weights, form, size=(16, 32)))


SEEDERS: dict[str, Callable[[Path], None]] = {
    "tf_bundle": _seed_tf_bundle,
    "onnx": _seed_onnx,
    "tflite": _seed_tflite,
}


# ------------------------------------------------------------------------------------ targets


def _import_and_load(importer: Callable[..., Any], *args: Any) -> None:
    """Runs an importer: its refusal (a PyDNetError) is expected; an import it accepts must give
    a weights.bin that the C loader accepts too."""
    import warnings

    from pydnet_engine import PyDNetError, UntrainedModelWarning, load_bytes
    from pydnet_engine.weights import encode_weights

    try:
        desc, tensors, _ = importer(*args)
    except PyDNetError:
        return
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UntrainedModelWarning)
            load_bytes(encode_weights(tensors, desc), threads=1)
    except PyDNetError as exc:
        raise AssertionError(f"an accepted import that the C loader refuses: {exc}") from exc


def _fix_block_checksums(index: bytes) -> bytes | None:
    """``index`` with the masked CRC-32C after each table block (index block, and the data blocks
    it points to) recomputed, or None when there is no footer to find them from."""
    from pydnet_engine.importers import tf_bundle as tb

    buf = bytearray(index)
    if len(buf) < 48:
        return None

    def fix(offset: int, size: int) -> bool:
        end = offset + size + 5
        if end > len(buf) - 48:
            return False
        crc = tb.crc32c(bytes(buf[offset : offset + size + 1]))
        masked = (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF
        buf[offset + size + 1 : end] = masked.to_bytes(4, "little")
        return True

    footer = bytes(buf[-48:])
    try:
        _, pos = tb._varint(footer, 0, 40)
        _, pos = tb._varint(footer, pos, 40)
        offset, pos = tb._varint(footer, pos, 40)
        size, _ = tb._varint(footer, pos, 40)
        if not fix(offset, size):
            return None
        for _, handle in tb._block_entries(bytes(buf[offset : offset + size])):
            o, p = tb._varint(handle, 0, len(handle))
            s, _ = tb._varint(handle, p, len(handle))
            fix(o, s)
    except Exception:  # the reader itself meets the same bytes next, and must refuse them
        pass
    return bytes(buf)


def _target_tf_bundle(work: Path) -> Callable[[bytes], None]:
    from pydnet_engine import PyDNetError
    from pydnet_engine.importers.tensorflow import plan_tf_checkpoint, tf_checkpoint_to_tensors
    from pydnet_engine.importers.tf_bundle import TFCheckpoint

    prefix = work / "ckpt"
    index_path = Path(f"{prefix}.index")
    shard_path = Path(f"{prefix}.data-00000-of-00001")

    def one(data: bytes) -> None:
        n = int.from_bytes(data[:4], "little") if len(data) >= 4 else 0
        index, shard = data[4 : 4 + n], data[4 + n :]
        shard_path.write_bytes(shard)
        fixed = _fix_block_checksums(index)
        for variant in (index,) if fixed in (None, index) else (index, fixed):
            index_path.write_bytes(variant)
            try:  # the index alone first (the authors' indexes come without their shards)
                plan_tf_checkpoint(TFCheckpoint(prefix, check_shards=False))
            except PyDNetError:
                continue  # the import would stop at the same place
            _import_and_load(tf_checkpoint_to_tensors, prefix)

    return one


def _target_onnx(work: Path) -> Callable[[bytes], None]:
    from pydnet_engine.importers.onnx import onnx_to_weights

    path = work / "model.onnx"

    def one(data: bytes) -> None:
        path.write_bytes(data)  # through a file, as the importer's own reading is fuzzed too
        _import_and_load(onnx_to_weights, path)

    return one


def _target_tflite(work: Path) -> Callable[[bytes], None]:
    from pydnet_engine.importers.tflite import tflite_to_weights

    return lambda data: _import_and_load(tflite_to_weights, data)


TARGETS: dict[str, Callable[[Path], Callable[[bytes], None]]] = {
    "tf_bundle": _target_tf_bundle,
    "onnx": _target_onnx,
    "tflite": _target_tflite,
}


def _worker(target: str, libfuzzer_args: list[str]) -> None:
    """Runs in a fresh process: the package imported under atheris's instrumentation."""
    import atheris

    with atheris.instrument_imports(include=["pydnet_engine"]):
        import pydnet_engine.importers.onnx
        import pydnet_engine.importers.tensorflow
        import pydnet_engine.importers.tflite  # noqa: F401
    scratch = Path(os.environ["PYDNET_FUZZ_SCRATCH"])
    atheris.Setup([sys.argv[0], *libfuzzer_args], TARGETS[target](scratch))
    atheris.Fuzz()


# ------------------------------------------------------------------------------------ driver


def _limits(args: argparse.Namespace) -> list[str]:
    if args.runs is None and args.seconds is None:
        args.seconds = DEFAULT_SECONDS
    out = []
    if args.runs is not None:
        out.append(f"-runs={args.runs}")
    out.append(f"-max_total_time={args.seconds or 0}")
    return out


# What each Python target's seed corpus is made with (tools/fuzz.py's seeders), as pip names.
SEED_NEEDS = {
    "tf_bundle": ("tensorflow",),
    "onnx": ("torch", "onnx"),
    "tflite": ("tensorflow", "tflite"),
}


def _missing(modules: tuple[str, ...]) -> list[str]:
    return [m for m in modules if importlib.util.find_spec(m) is None]


def _run_python(args: argparse.Namespace) -> int:
    # Checked here, before the seeds are made: the worker would die on its first import.
    if _missing(("atheris",)):
        print(
            "fuzz.py: error: the Python targets need atheris (libFuzzer's engine for Python): "
            "pip install atheris",
            file=sys.stderr,
        )
        return 2  # not 1: that is a finding
    replay = any(not a.startswith("-") for a in args.libfuzzer)
    missing = [] if replay else _missing(SEED_NEEDS[args.target])
    if missing:
        print(
            f"fuzz.py: error: the {args.target} target's seeds are made with "
            f"{' and '.join(missing)}: pip install {' '.join(missing)}",
            file=sys.stderr,
        )
        return 2
    work = Path(args.work or ROOT / "csrc" / "build" / "fuzz-py" / args.target).resolve()
    seeds, corpus = work / "seeds", work / "corpus"
    for folder in (seeds, corpus):
        folder.mkdir(parents=True, exist_ok=True)
    if not replay:
        for old in seeds.iterdir():
            old.unlink()
        SEEDERS[args.target](seeds)
        largest = max(p.stat().st_size for p in seeds.iterdir())
        print(f"fuzz.py: {len(list(seeds.iterdir()))} seeds in {seeds} ({largest} bytes at most)")
    options = [
        *([] if replay else _limits(args)),
        "-timeout=30",
        "-rss_limit_mb=3072",
        "-print_final_stats=1",
        f"-artifact_prefix={work}/",
        *args.libfuzzer,
    ]
    if not replay:
        options += [f"-max_len={largest + 4096}", str(corpus), str(seeds)]
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", args.target, "--"]
    # The files each input is written to, in memory where there is a tmpfs.
    shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
    with tempfile.TemporaryDirectory(prefix=f"fuzz-{args.target}-", dir=shm) as scratch:
        env = {**os.environ, "PYDNET_FUZZ_SCRATCH": scratch}
        return subprocess.call([*command, *options], env=env)


def _run_c(args: argparse.Namespace) -> int:
    if shutil.which("make") is None:
        print(
            "fuzz.py: error: the C targets are built with make and clang: install both",
            file=sys.stderr,
        )
        return 2
    # FUZZ_DIR, not BUILD: the binaries, corpus and findings go to the working folder itself
    work = Path(args.work or ROOT / "csrc" / "build" / "fuzz").resolve()
    command = ["make", "-C", str(ROOT / "csrc"), f"FUZZ_DIR={work}", C_TARGETS[args.target]]
    if args.runs is None and args.seconds is None:
        args.seconds = DEFAULT_SECONDS
    command.append(f"FUZZ_SECONDS={args.seconds or 0}")
    if args.runs is not None:
        command.append(f"FUZZ_RUNS={args.runs}")
    if args.libfuzzer:
        print("fuzz.py: libFuzzer options go to the binary itself for C targets", file=sys.stderr)
        return 2
    return subprocess.call(command)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        _worker(argv[1], argv[3:])
        return 0  # not reached: atheris.Fuzz exits
    parser = argparse.ArgumentParser(
        prog="fuzz.py",
        description="Coverage-guided fuzzing of the file readers (see the module docstring).",
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("target", choices=[*PYTHON_TARGETS, *C_TARGETS])
    parser.add_argument("--runs", type=int, help="stop after this many executions")
    parser.add_argument(
        "--seconds", type=int, help=f"stop after this long (default {DEFAULT_SECONDS} s)"
    )
    parser.add_argument("--work", help="the working folder (corpus, findings)")
    parser.add_argument(
        "libfuzzer", nargs="*", help="after --: libFuzzer options or inputs to replay"
    )
    args = parser.parse_args(argv)
    # libFuzzer takes a negative -runs and -max_total_time=0 as no limit: not what was asked
    for name in ("runs", "seconds"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name} must be at least 1, got {value}")
    if args.target in C_TARGETS:
        return _run_c(args)
    return _run_python(args)


if __name__ == "__main__":
    sys.exit(main())
