"""Resolution and sample-count limits, checked before any render or capture starts.

Dr.Jit indexes arrays with 32-bit integers, and a Mitsuba render evaluates every sample of an image
in one wavefront: a film of ``w × h`` pixels with ``C`` channels is one array of ``w·h·C`` floats,
and the sample indices run to ``w·h·spp``. Both must stay below 2³² (``res=100000`` overflowed),
and the film (with its copies: the accumulator, the developed image, the NumPy array) must fit in
memory (``res=25000`` grew past 24 GB before the kernel killed it). ``spp = 0`` divides by zero in
the sampler (SIGFPE); ``res = 0`` fails later with a traceback. :func:`check_render_size` refuses
all of these with one message naming the value and the limit.

Memory model (measured on the bundled spheres scene, ``llvm_ad_rgb``: 512² → 1024² at 16 spp added
46 MB for 0.79 M pixels): :data:`BYTES_PER_PIXEL` = 64 and :data:`BYTES_PER_SAMPLE` = 4, compared
with the memory the system says is available (``MemAvailable``), times :data:`MEMORY_FRACTION`.
"""

from __future__ import annotations

import os

from .errors import PhysheadError

INDEX_LIMIT = 1 << 32          # Dr.Jit's 32-bit array sizes
FILM_CHANNELS = 8              # RGB, alpha, weight and a few AOVs: the 2³² check is per float
BYTES_PER_PIXEL = 64
BYTES_PER_SAMPLE = 4
MEMORY_FRACTION = 0.75


class RenderLimitError(PhysheadError, ValueError):
    """A resolution or sample count that cannot be rendered; names the value and the limit."""


def available_memory() -> int | None:
    """Bytes the system can still give this process (``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_render_size(width, height, spp, *, what: str = "render", channels: int = FILM_CHANNELS,
                      memory: int | None = None) -> None:
    """Raise :class:`RenderLimitError` unless a ``width × height`` image at ``spp`` samples per
    pixel can be rendered here. ``what`` names the source in the message (scene file, option)."""
    for name, v in (("width", width), ("height", height), ("spp", spp)):
        if isinstance(v, bool) or not isinstance(v, int):
            raise RenderLimitError(f"{what}: {name} = {v!r} must be an integer")
        if v < 1:
            raise RenderLimitError(f"{what}: {name} = {v} must be >= 1")
    pixels = width * height
    if pixels * channels >= INDEX_LIMIT:
        raise RenderLimitError(f"{what}: {width}x{height} pixels × {channels} channels = "
                               f"{pixels * channels} floats reaches Dr.Jit's 32-bit array limit "
                               f"2^32 = {INDEX_LIMIT} (at most {(INDEX_LIMIT - 1) // channels} pixels)")
    if pixels * spp >= INDEX_LIMIT:
        raise RenderLimitError(f"{what}: {width}x{height} pixels × {spp} spp = {pixels * spp} "
                               f"samples reaches Dr.Jit's 32-bit index limit 2^32 = {INDEX_LIMIT}")
    need = pixels * BYTES_PER_PIXEL + pixels * spp * BYTES_PER_SAMPLE
    memory = available_memory() if memory is None else memory
    if memory is not None and need > MEMORY_FRACTION * memory:
        raise RenderLimitError(f"{what}: {width}x{height} at {spp} spp needs about "
                               f"{need / 2**30:.1f} GiB, more than {MEMORY_FRACTION:.0%} of the "
                               f"{memory / 2**30:.1f} GiB available")
