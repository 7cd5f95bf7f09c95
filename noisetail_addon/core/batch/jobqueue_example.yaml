# An example dask-jobqueue configuration for `python -m noisetail_addon batch ... --cluster slurm
# --cluster-config this.yaml --jobs 100` (or --cluster pbs with the pbs section).
# Each batch job is one machine running one Dask worker process per core, one thread each (the
# solve's ONNX Runtime and BLAS then do not fight over cores). Every machine needs the project
# installed (the same virtual environment on shared storage) and must see the takes and OUT at the
# same paths as the machine that runs the command (shared storage).
jobqueue:
  slurm:
    cores: 16                 # cores per job (one machine)
    processes: 16             # worker processes per job: one per core
    memory: 64GB              # per job; each worker gets memory / processes (a solve peaks near 0.5 GB)
    walltime: "08:00:00"      # a night's queue
    queue: mocap              # the partition
    account: studio
    interface: null           # set to the network interface the machines share (e.g. ib0) if needed
    local-directory: /tmp     # the workers' spill folder (node-local disk)
    python: /shared/noisetail/.venv/bin/python   # the workers' interpreter (default: this one's path)
    job-script-prologue:
      - "source /shared/noisetail/.venv/bin/activate"
      - "export OMP_NUM_THREADS=1"
    worker-extra-args:
      - "--lifetime"          # leave before the walltime ends, so no take is cut at the limit
      - "7h50m"
      - "--lifetime-stagger"
      - "5m"
  pbs:
    cores: 16
    processes: 16
    memory: 64GB
    walltime: "08:00:00"
    queue: mocap
    account: studio
    interface: null
    local-directory: /tmp
    python: /shared/noisetail/.venv/bin/python
    job-script-prologue:
      - "source /shared/noisetail/.venv/bin/activate"
      - "export OMP_NUM_THREADS=1"
    worker-extra-args: ["--lifetime", "7h50m", "--lifetime-stagger", "5m"]
