"""What machine a number was measured on: the CPU model and its widest SIMD (benchmark headers).

The project's machines differ up to 3× on the same benchmark (AVX-512 vs AVX2 only), so every
benchmark prints :func:`describe` in its header.
"""

from __future__ import annotations

import os
import platform


def cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def simd() -> str:
    """``AVX-512``, ``AVX2``, ``AVX`` or ``SSE`` (x86), else the machine name."""
    f = cpu_flags()
    for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse2", "SSE")):
        if flag in f:
            return name
    return platform.machine()


def describe() -> str:
    """One line: CPU model, widest SIMD, core count (e.g. ``AMD EPYC, AVX2, 2 cores``)."""
    return f"{cpu_model()}, {simd()}, {os.cpu_count()} cores"
