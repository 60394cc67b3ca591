"""physhead_mi.hair: hair strands — file formats, cleaning, resampling, frames, neighbours, curves.

Modules: :mod:`.strands` (the ``Strands`` container), :mod:`.io` (``read_strands`` /
``write_strands``: .hair, .data, .npz, .npy, .ply), :mod:`.clean` (``clean_strands`` with a
report), :mod:`.resample` (``resample_arclength``), :mod:`.roots` (choose / densify strands in root
space), :mod:`.frames` (``segment_frames``: RMF and TNB), :mod:`.neighbours` (strand k-NN graph),
:mod:`.curves` (Mitsuba curve files + ``hair`` BSDF), :mod:`.prepare` (file → render-ready strands),
:mod:`.groom` (procedural grooms, simulator side). See docs/hair.md.
"""
