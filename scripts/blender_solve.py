"""Solve takes into .blend files with Blender itself (or the bpy module).

    blender -b --factory-startup --python-exit-code 1 -P scripts/blender_solve.py -- solve TAKE --blend OUT.blend
    blender -b --factory-startup --python-exit-code 1 -P scripts/blender_solve.py -- batch FOLDER --out DIR
    python scripts/blender_solve.py -- solve TAKE --blend OUT.blend          (bpy module)

Arguments after ``--`` go to ``noisetail_addon.blender_cli`` (``-- --help`` lists them). Exits
with the command's status (non-zero when any take failed), so CI and render farms can trust it.
"""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from noisetail_addon.blender_cli import main  # noqa: E402

argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
status = main(argv)
if status:
    # SystemExit ends Blender with this status (and --python-exit-code covers uncaught errors).
    sys.exit(status)
