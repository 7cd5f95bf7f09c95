"""Training data: motion retargeted onto NoiseTail's 24-joint body (part A of "Training data").

- ``skeleton``: source skeletons (``SourceMotion``), FK, resampling; the shared corpus reader.
- ``retarget``: mapping tables (``mappings/<tag>.json``) and the retargeter.
- ``amass`` / ``bvh``: AMASS-style ``.npz`` and BVH readers feeding the same prepared format.
- ``checks``, ``splits``, ``corpus``, ``contact_sheet``, ``prepare``: the ``prepare`` pipeline.
- ``bvh_extra``: a folder of BVH folders in several skeletons (``bvh_extra.json``: folder -> mapping,
  units, up axis, take naming), prepared with the corpus (``prepare --bvh-extra DIR``).

CLI: ``python -m training.data prepare --corpus DIR --out DIR [--fps N] [--limit N]``.
"""
