"""Build of the optional native compositing kernel (rosejax.raster._rasterc).

All project metadata lives in pyproject.toml; this file only adds the C extension. The
extension is optional: if it cannot be compiled, the install still succeeds and rosejax uses
its pure-JAX compositing (``rosejax.raster.native.available()`` is then False).

Flags: -O3, -march=x86-64-v2 on x86-64 when the compiler knows it (never -march=native: wheels
may move between machines; the AVX2 and AVX-512 versions of the kernels are compiled in as
well and picked at run time from the CPU's features), and -fopenmp when the compiler accepts
it (otherwise a single-threaded build; ROSEJAX_NO_OPENMP=1 forces that).
"""

from __future__ import annotations

import os
import platform
import shutil
import sys
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def _compiles(compiler, flags: list[str], code: str, link: bool) -> bool:
    """Whether ``code`` compiles (and links into a shared object) with ``flags``."""
    tmp = tempfile.mkdtemp(prefix="rosejax-probe-")
    try:
        src = os.path.join(tmp, "probe.c")
        with open(src, "w") as f:
            f.write(code)
        objs = compiler.compile([src], output_dir=tmp, extra_postargs=flags)
        if link:
            compiler.link_shared_object(objs, os.path.join(tmp, "probe.so"), extra_postargs=flags)
        return True
    except Exception:  # noqa: BLE001 - any compiler or linker failure means "no"
        return False
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


_OPENMP_PROBE = "#include <omp.h>\nint f(void) { int n = 0;\n#pragma omp parallel\n{ n = omp_get_num_threads(); }\nreturn n; }\n"


class OptionalBuildExt(build_ext):
    """build_ext that picks the flags the compiler supports and never fails the install."""

    def build_extension(self, ext):
        try:
            if self.compiler.compiler_type == "msvc":
                ext.extra_compile_args = ["/O2", "/openmp"]
            else:
                base = ["-O3", "-Wno-psabi"]
                if platform.machine().lower() in ("x86_64", "amd64") and _compiles(
                        self.compiler, base + ["-march=x86-64-v2"], "int f(void) { return 0; }\n", link=False):
                    base.append("-march=x86-64-v2")
                omp = ["-fopenmp"]
                use_omp = os.environ.get("ROSEJAX_NO_OPENMP", "0") != "1" and _compiles(
                    self.compiler, base + omp, _OPENMP_PROBE, link=True)
                ext.extra_compile_args = base + (omp if use_omp else [])
                ext.extra_link_args = omp if use_omp else []
                print(f"rosejax: building {ext.name} with {' '.join(ext.extra_compile_args)}"
                      f"{'' if use_omp else ' (no OpenMP: single-threaded)'}")
            super().build_extension(ext)
        except Exception as err:  # noqa: BLE001 - the extension is optional
            print(f"rosejax: WARNING: could not build the native compositing kernel ({err}); "
                  "rosejax will use the pure-JAX path", file=sys.stderr)


setup(
    ext_modules=[
        Extension(
            "rosejax.raster._rasterc",
            sources=["rosejax/raster/_native/raster.c"],
            # the XLA FFI C API header (vendored: no jaxlib needed to build)
            depends=["rosejax/raster/_native/xla_ffi_c_api.h"],
            optional=True,
        )
    ],
    cmdclass={"build_ext": OptionalBuildExt},
)
