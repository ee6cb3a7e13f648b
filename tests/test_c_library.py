"""The standalone C build (csrc/Makefile): the C test suite, the `pydnet` CLI against the Python
package, the install and the documented example, and the AArch64 cross build under qemu.

The build runs once per session into a temporary folder (make -C csrc BUILD=...), so it never
touches csrc/build or the installed Python extension.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

import pydnet_engine
from pydnet_engine.weights import Descriptor, encode_weights, random_state

ROOT = Path(__file__).resolve().parent.parent
CSRC = ROOT / "csrc"
JOBS = str(min(4, os.cpu_count() or 1))


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _make(build: Path, *targets: str, extra: tuple[str, ...] = (), timeout: int = 600):
    cmd = ["make", "-C", str(CSRC), f"BUILD={build}", f"-j{JOBS}", *extra, *targets]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        pytest.fail(
            f"{' '.join(cmd)} failed ({result.returncode}):\n{result.stdout[-4000:]}\n"
            f"{result.stderr[-4000:]}"
        )
    return result


@pytest.fixture(scope="session")
def c_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The native build: libraries, CLI, test programs and the example."""
    if shutil.which("make") is None or _compiler() is None:
        pytest.skip("the C build needs make and a C compiler (cc or gcc) on PATH")
    build = tmp_path_factory.mktemp("c-build")
    _make(build, "all", "tests", "examples")
    return build


def _run(args, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kwargs
    )


def _closing_counts(output: str) -> tuple[int, int]:
    match = re.search(r"(\d+) passed, (\d+) failed", output.strip().splitlines()[-1])
    assert match, f"no closing 'N passed, N failed' line:\n{output[-2000:]}"
    return int(match.group(1)), int(match.group(2))


# ---------------------------------------------------------------------------- the C suite


def test_c_test_suite(c_build: Path) -> None:
    """Kernels vs naive C, the model vs golden.bin (torch) and vs scalar, every error path."""
    result = _run([c_build / "tests" / "pydnet_tests", "--data", CSRC / "tests"])
    passed, failed = _closing_counts(result.stdout)
    assert result.returncode == 0 and failed == 0, result.stdout[-6000:] + result.stderr[-6000:]
    assert passed >= 20


def test_caller_buffer_allocates_nothing(c_build: Path) -> None:
    result = _run([c_build / "tests" / "test_noalloc"])
    assert result.returncode == 0, result.stdout + result.stderr
    assert _closing_counts(result.stdout)[1] == 0
    # The control: measuring a path that grows a workspace must fail, or the test proves nothing.
    control = _run([c_build / "tests" / "test_noalloc", "--control-fail"])
    assert control.returncode == 1, control.stdout + control.stderr
    assert "made" in control.stderr and _closing_counts(control.stdout)[0] == 0


def test_cli_script(c_build: Path, tmp_path: Path) -> None:
    """csrc/tests/cli_test.sh: every option and each kind of bad input, as make test runs it."""
    script = CSRC / "tests" / "cli_test.sh"
    result = _run(["sh", script, c_build / "pydnet", c_build / "tests" / "make_weights", tmp_path])
    assert result.returncode == 0, result.stdout + result.stderr
    assert _closing_counts(result.stdout)[1] == 0


# ---------------------------------------------------------------------------- the CLI vs Python


def write_ppm(path: Path, rgb: np.ndarray) -> None:
    h, w, _ = rgb.shape
    path.write_bytes(f"P6\n{w} {h}\n255\n".encode() + np.ascontiguousarray(rgb).tobytes())


def read_pfm(path: Path) -> np.ndarray:
    data = path.read_bytes()
    magic, size, scale, rest = data.split(b"\n", 3)
    assert magic == b"Pf"
    w, h = (int(v) for v in size.split())
    assert float(scale) < 0, "little-endian PFM has a negative scale"
    values = np.frombuffer(rest, dtype="<f4", count=w * h).reshape(h, w)
    return values[::-1]  # PFM rows run bottom to top


def read_pgm16(path: Path) -> np.ndarray:
    data = path.read_bytes()
    magic, size, maxval, rest = data.split(b"\n", 3)
    assert magic == b"P5" and maxval == b"65535"
    w, h = (int(v) for v in size.split())
    return np.frombuffer(rest, dtype=">u2", count=w * h).reshape(h, w)


@pytest.fixture(scope="session")
def pydnet_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """PyD-Net (IROS 2018) with pydnet_engine's random initialisation."""
    desc = Descriptor(untrained=True)
    path = tmp_path_factory.mktemp("cli") / "pydnet.bin"
    path.write_bytes(encode_weights(random_state(desc, seed=7), desc))
    return path


@pytest.fixture(scope="session")
def astronaut_ppm(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    data = pytest.importorskip("skimage.data")
    img = data.astronaut()
    path = tmp_path_factory.mktemp("ppm") / "astronaut.ppm"
    write_ppm(path, img)
    return path, img


@pytest.mark.filterwarnings("ignore::pydnet_engine.UntrainedModelWarning")
@pytest.mark.parametrize("level", [1, 3])
def test_cli_output_equals_python(
    c_build: Path, pydnet_weights: Path, astronaut_ppm, tmp_path: Path, level: int
) -> None:
    """The issue's criterion: the CLI's PFM equals pydnet_engine's infer() within 1e-6, on the
    same image and weights (same ISA and convolution algorithm on both sides)."""
    ppm, img = astronaut_ppm
    model = pydnet_engine.load(pydnet_weights, threads=2)
    want = model.infer(img, level)
    pfm, pgm = tmp_path / "d.pfm", tmp_path / "d.pgm"
    for out in (pfm, pgm):
        options = ["--level", level, "--threads", 2, "--isa", model.isa]
        result = _run([c_build / "pydnet", "-w", pydnet_weights, "-i", ppm, "-o", out, *options])
        assert result.returncode == 0, result.stderr
        assert "inference" in result.stdout and " ms" in result.stdout
    got = read_pfm(pfm)
    assert got.shape == want.shape == img.shape[:2]
    diff = float(np.abs(got.astype(np.float64) - want).max())
    print(f"level {level}: CLI vs pydnet_engine max |difference| {diff:.3g} ({model.isa})")
    assert diff <= 1e-6, f"level {level}: CLI vs Python max |difference| {diff:.3g}"
    # The 16-bit PGM: round(65535 * d / output_scale), the rule --help documents.
    scale = float(np.float32(model.info.output_scale))
    expected = np.clip(np.floor(65535.0 * got.astype(np.float64) / scale + 0.5), 0, 65535)
    np.testing.assert_array_equal(read_pgm16(pgm), expected.astype(np.uint16))


@pytest.mark.filterwarnings("ignore::pydnet_engine.UntrainedModelWarning")
def test_cli_measured_plan(c_build: Path, pydnet_weights: Path, astronaut_ppm, tmp_path: Path):
    """--plan measure prints the plan it measured and runs with it; that plan given back to the
    CLI and to pydnet_engine gives the same output, and its layers ran as it says."""
    ppm, img = astronaut_ppm
    pfm = tmp_path / "d.pfm"
    base = [c_build / "pydnet", "-w", pydnet_weights, "-i", ppm, "-o", pfm, "--threads", 2]
    result = _run([*base, "--plan", "measure"])
    assert result.returncode == 0, result.stderr
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith("pydnet: plan: ")]
    assert len(lines) == 1
    plan = lines[0].removeprefix("pydnet: plan: ")
    # the level-1 decoder, band-fused at 256x512, gets a measured band (4 to 32 of 128 rows)
    bands = [e for e in plan.split(",") if e.startswith("L1.estimator=rows")]
    assert len(bands) == 1 and 4 <= int(bands[0].removeprefix("L1.estimator=rows")) <= 32, plan
    measured = read_pfm(pfm)
    assert _run([*base, "--plan", plan, "-q"]).returncode == 0
    np.testing.assert_array_equal(read_pfm(pfm), measured)
    model = pydnet_engine.load(pydnet_weights, threads=2, plan=plan)
    assert set(plan.split(",")) <= set(model.plan.split(","))
    diff = float(np.abs(measured.astype(np.float64) - model.infer(img, 1)).max())
    assert diff <= 1e-6, f"CLI vs Python max |difference| {diff:.3g}"


@pytest.mark.parametrize(
    "case",
    [
        "missing weights",
        "missing image",
        "bad ppm",
        "bad weights",
        "bad level",
        "no args",
        "bad plan",
        "measure missing weights",
        "measure bad weights",
    ],
)
def test_cli_errors(c_build: Path, pydnet_weights: Path, astronaut_ppm, tmp_path: Path, case):
    """Each failure: a non-zero exit status (not a signal) and a message on stderr."""
    ppm, _ = astronaut_ppm
    bad_ppm = tmp_path / "bad.ppm"
    bad_ppm.write_bytes(b"P6\n4 4\n255\n\x00\x01")
    bad_weights = tmp_path / "bad.bin"
    bad_weights.write_bytes(pydnet_weights.read_bytes()[:5000])
    out = tmp_path / "d.pfm"
    args = {
        "missing weights": ["-w", tmp_path / "none.bin", "-i", ppm, "-o", out],
        "missing image": ["-w", pydnet_weights, "-i", tmp_path / "none.ppm", "-o", out],
        "bad ppm": ["-w", pydnet_weights, "-i", bad_ppm, "-o", out],
        "bad weights": ["-w", bad_weights, "-i", ppm, "-o", out],
        "bad level": ["-w", pydnet_weights, "-i", ppm, "-o", out, "--level", 7],
        "no args": [],
        "bad plan": ["-w", pydnet_weights, "-i", ppm, "-o", out, "--plan", "L1.disp3=fast"],
        "measure missing weights": ["-w", tmp_path / "none.bin", "-i", ppm, "-o", out,
                                    "--plan", "measure"],
        "measure bad weights": ["-w", bad_weights, "-i", ppm, "-o", out, "--plan", "measure"],
    }[case]  # fmt: skip
    result = _run([c_build / "pydnet", *args])
    assert result.returncode in (1, 2), f"exit status {result.returncode}: {result.stderr}"
    assert result.stderr.startswith("pydnet: ") and len(result.stderr.strip()) > 12
    assert not out.exists()


# ---------------------------------------------------------------------------- install, docs


def test_shared_library_exports_only_the_api(c_build: Path) -> None:
    if shutil.which("nm") is None:
        pytest.skip("nm (binutils) is not installed")
    result = _run(["nm", "-D", "--defined-only", c_build / "libpydnet.so"])
    assert result.returncode == 0, result.stderr
    names = [line.split()[-1] for line in result.stdout.splitlines() if " T " in line]
    assert "pydnet_infer_frame_in_buffer" in names and "pydnet_load_from_memory" in names
    assert all(n.startswith("pydnet_") for n in names), f"exports beyond the API: {names}"


def _symbols(obj: Path, *flags: str) -> set[str]:
    result = _run(["nm", *flags, obj])
    assert result.returncode == 0, result.stderr
    return {line.split()[-1] for line in result.stdout.splitlines() if line.strip()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A loop of the graph as a path whose last node is its first, or None."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        for nxt in sorted(graph[node]):
            if nxt in path:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in done:
                found = visit(nxt, [*path, nxt])
                if found:
                    return found
        done.add(node)
        return None

    for start in sorted(graph):
        found = None if start in done else visit(start, [start])
        if found:
            return found
    return None


def test_library_objects_call_one_way(c_build: Path) -> None:
    """No two of the library's objects call each other, directly or round a longer loop (nm:
    each object's undefined symbols against the others' definitions): the roles of csrc/ depend
    one way, api -> parse, prepack; forward -> plan -> kernels; profile -> forward."""
    if shutil.which("nm") is None:
        pytest.skip("nm (binutils) is not installed")
    root = c_build / "obj"
    objects = {obj.relative_to(root).as_posix(): obj for obj in sorted(root.rglob("*.o"))}
    owner = {
        s: name for name, obj in objects.items() for s in _symbols(obj, "-g", "--defined-only")
    }
    graph = {
        name: {owner[s] for s in _symbols(obj, "-u") if owner.get(s, name) != name}
        for name, obj in objects.items()
    }
    # The graph is read right: the arrows the design has are there.
    for caller, callee in [
        ("src/api.o", "src/parse.o"),
        ("src/api.o", "src/prepack.o"),
        ("src/forward.o", "src/plan.o"),
        ("src/profile.o", "src/forward.o"),
        ("src/prepack.o", "kernels/dispatch.o"),
        ("kernels/dispatch.o", "kernels/gemm_scalar.o"),
    ]:
        assert callee in graph[caller], f"{caller} -> {callee} missing from {graph[caller]}"
    assert _cycle(graph) is None, f"library objects that call each other: {_cycle(graph)}"


def test_install_and_documented_example(c_build: Path, tmp_path: Path) -> None:
    """make install, then the example of docs/embedding.md built exactly as the doc says, both
    against the static and the shared library, and run on real weights."""
    prefix = tmp_path / "prefix"
    _make(c_build, "install", extra=(f"PREFIX={prefix}",))
    installed = ["lib/libpydnet.a", "lib/libpydnet.so", "include/pydnet.h", "bin/pydnet"]
    for name in [*installed, "lib/pkgconfig/pydnet.pc"]:
        assert (prefix / name).is_file(), name
    cc = _compiler()
    example = CSRC / "examples" / "depth_from_frame.c"
    weights = tmp_path / "w.bin"
    assert _run([c_build / "tests" / "make_weights", "pydnet", weights]).returncode == 0
    include, lib = f"-I{prefix}/include", prefix / "lib"
    builds = {
        "static": [lib / "libpydnet.a", "-pthread", "-lm"],
        "shared": [f"-L{lib}", "-lpydnet", f"-Wl,-rpath,{lib}"],
    }
    for kind, link in builds.items():
        exe = tmp_path / f"depth-{kind}"
        result = _run([cc, example, include, *link, "-o", exe])
        assert result.returncode == 0, f"{kind}: {result.stderr}"
        result = _run([exe, weights, 2])
        assert result.returncode == 0, f"{kind}: {result.stderr}"
        assert result.stdout.count("frame ") == 2 and "disparity" in result.stdout


def test_docs_example_is_the_built_one() -> None:
    """docs/embedding.md shows csrc/examples/depth_from_frame.c verbatim, so what the doc shows
    is what CI compiles and runs."""
    doc = (ROOT / "docs" / "embedding.md").read_text(encoding="utf-8")
    source = (CSRC / "examples" / "depth_from_frame.c").read_text(encoding="utf-8")
    blocks = re.findall(r"```c\n(.*?)```", doc, re.S)
    assert source in blocks, "the example in docs/embedding.md differs from the source file"


# ---------------------------------------------------------------------------- AArch64 under qemu


def test_aarch64_under_qemu(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The C tests (NEON micro-kernels included) cross-compiled and run under qemu-aarch64."""
    if os.environ.get("PYDNET_CI_AARCH64_DONE") == "1":
        pytest.skip("already run in this CI run by .ci/run's C block (make CC=aarch64-... test)")
    cross, qemu = shutil.which("aarch64-linux-gnu-gcc"), shutil.which("qemu-aarch64")
    if shutil.which("make") is None or cross is None or qemu is None:
        pytest.skip(
            "needs aarch64-linux-gnu-gcc and qemu-aarch64 "
            "(apt-get install gcc-aarch64-linux-gnu qemu-user)"
        )
    build = tmp_path_factory.mktemp("c-build-aarch64")
    result = _make(build, "test", extra=("CC=aarch64-linux-gnu-gcc",), timeout=900)
    out = result.stdout
    assert "pyd_f32_gemm_ukernel_8x8__neon" in out, "the NEON micro-kernel was not tested"
    kernels_line = out.split("GEMM micro-kernels in this build:")[1].split("\n")[0]
    assert "(not on this CPU)" not in kernels_line
    assert re.search(r"pydnet_tests: \d+ passed, 0 failed", out), out[-4000:]
    assert re.search(r"test_noalloc: \d+ passed, 0 failed", out), out[-4000:]
    assert re.search(r"cli_test: \d+ passed, 0 failed", out), out[-4000:]
    head = (build / "pydnet").read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and struct.unpack("<H", head[18:20])[0] == 183  # EM_AARCH64
