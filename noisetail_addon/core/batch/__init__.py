"""Batch solving of a session's takes on Dask, subject by subject (bpy-free).

    python -m noisetail_addon batch shoot/ -o overnight/          # a LocalCluster, a worker per core
    python -m noisetail_addon batch session.json -o OUT --scheduler tcp://HOST:8786

``session`` finds the takes and their subjects, ``runner`` plans and runs them (one take per Dask
task; ``worker`` is what a task runs), ``manifest`` keeps what was done (resume, retries, atomic
outputs), ``report`` writes the morning report, ``cluster`` makes the Dask cluster. Importing this
package imports neither Dask nor the solve: ``add_batch_parser`` only declares the command.
See docs/batch.md.
"""

from .cli import add_batch_parser

__all__ = ["add_batch_parser"]
