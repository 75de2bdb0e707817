"""The numeric platform a corpus is built on: what, beside the inputs, the config and the
code, decides the last bits of its numbers (README "Reproducibility")."""

from __future__ import annotations

__all__ = ["numeric_platform"]


def numeric_platform() -> dict[str, str]:
    """The machine's floating-point platform, as far as it decides the numbers: the CPU,
    the SIMD level numpy dispatches to, the CPU numba compiles for, and the BLAS kernel.

    The corpus version is the same for the same inputs, config and lsfcorpus on the same
    kind of machine; on another CPU kind the kernels sum in another order, the results
    differ in their last bits and the version differs (README "Reproducibility"). Never
    fails: a piece that cannot be read is ``unknown``."""
    import platform

    out = {"machine": platform.machine() or "unknown", "cpu": platform.processor() or "unknown",
           "numpy_simd": "unknown", "numba_cpu": "unknown", "blas": "unknown"}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        if names:
            out["cpu"] = names[0]
    except OSError:
        pass
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

        on = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
        out["numpy_simd"] = on[-1] if on else "baseline"
    except ImportError:
        pass
    try:
        import llvmlite.binding as llvm
        import numba

        out["numba_cpu"] = numba.config.CPU_NAME or llvm.get_host_cpu_name()
    except ImportError:
        pass
    try:
        from threadpoolctl import threadpool_info

        blas = [f"{i.get('internal_api')} {i.get('version')} ({i.get('architecture')})"
                for i in threadpool_info() if i.get("user_api") == "blas"]
        if blas:
            out["blas"] = ", ".join(blas)
    except ImportError:
        pass
    return out
