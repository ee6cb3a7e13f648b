"""Build: compiles the C library in csrc/ into the cffi extension pydnet_engine._pydnet."""

from setuptools import setup

setup(
    package_dir={"pydnet_engine": "engine"},
    packages=["pydnet_engine"],
    cffi_modules=["engine/_build_ffi.py:ffibuilder"],
)
