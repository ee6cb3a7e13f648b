"""cffi build script (API mode) for pydnet_engine._pydnet.

The declarations come from the C headers themselves (the region between their CDEF markers), so the
binding cannot drift from the library: csrc/ is the single source of truth.
"""

from __future__ import annotations

import os
import re

from cffi import FFI

# Paths relative to the project root (the directory of setup.py), as setuptools wants them.
_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
_CSRC = "csrc"

LIBRARY_SOURCES = [
    "csrc/src/model.c",
    "csrc/src/loader.c",
    "csrc/src/dispatch.c",
    "csrc/kernels/gemm_scalar.c",
    "csrc/kernels/conv3x3_im2col.c",
    "csrc/kernels/deconv2x2_scalar.c",
    "csrc/kernels/resize_scalar.c",
    "csrc/kernels/head_scalar.c",
]

COMPILE_ARGS = ["-std=c11", "-O3", "-fopenmp", "-fvisibility=hidden"]
LINK_ARGS = ["-fopenmp"]


def _cdef_region(relative_path: str, marker: str) -> str:
    with open(os.path.join(_ROOT, relative_path), encoding="utf-8") as f:
        text = f.read()
    match = re.search(rf"/\* {marker}_BEGIN \*/(.*?)/\* {marker}_END \*/", text, re.S)
    if match is None:
        raise RuntimeError(f"{relative_path}: no {marker}_BEGIN/_END region")
    return match.group(1).replace("PYDNET_API ", "")


ffibuilder = FFI()
ffibuilder.cdef(
    _cdef_region("csrc/include/pydnet.h", "PYDNET_CDEF")
    + _cdef_region("csrc/kernels/kernels.h", "PYDNET_KERNELS_CDEF")
    + '\nextern "Python" void _pydnet_layer_hook(void *, const pydnet_tensor_view *);\n'
)
ffibuilder.set_source(
    "pydnet_engine._pydnet",
    '#include "pydnet.h"\n#include "kernels.h"\n',
    sources=LIBRARY_SOURCES,
    include_dirs=[f"{_CSRC}/include", f"{_CSRC}/kernels"],
    extra_compile_args=COMPILE_ARGS,
    extra_link_args=LINK_ARGS,
)

if __name__ == "__main__":
    os.chdir(_ROOT)
    ffibuilder.compile(verbose=True)
