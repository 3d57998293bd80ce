"""What a run's numbers depend on besides its settings: the host and the libraries.

The same seed can take another path on another CPU (the first fit's floating point differs
with the BLAS kernels and thread count the host picks), so each session of a run records
this beside the report (``report.json`` ``"sessions"``), and a figure can say whose it is.
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

LIBRARIES = ("numpy", "scipy", "torch", "casadi", "gymnasium", "stable-baselines3")
"""The libraries whose arithmetic a run's path goes through."""


def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what ``platform`` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def usable_cores() -> int:
    """The cores this process may use: its CPU affinity and its cgroup's CPU quota (a
    container's or a batch job's limit), not the machine's count (loky's ``cpu_count``, which
    reads both, so that workers and threads never outnumber what the process gets)."""
    from joblib.externals.loky import cpu_count

    return cpu_count()


def set_torch_threads_to_usable_cores() -> None:
    """torch on :func:`usable_cores` threads, for the commands that read a run (evaluate,
    export, falsify, report): torch's own default is the machine's count, which a container's
    quota can undercut, more OpenMP threads than cores slow batched rollouts many times over,
    and the run's recorded ``torch_threads`` are those of the host that trained it."""
    import torch

    torch.set_num_threads(usable_cores())


def environment(torch_threads: int) -> dict[str, Any]:
    """The host, the Python and library versions and the threads of this process."""
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "libraries": versions,
        "torch_threads": torch_threads,
    }
