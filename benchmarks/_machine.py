"""The machine a benchmark ran on, for its JSON record (imported by the benchmark
scripts, which run with this folder on the import path)."""

import datetime
import os
import platform

import jax
import numpy as np
import scipy


def machine(load_start, load_end=None, **extra) -> dict:
    """The date (UTC), Python, platform, CPUs, the load average at the start (and
    end, if given), the versions of JAX, jaxlib, SciPy and NumPy, the JAX device; then
    `extra`."""
    out = {
        "date": datetime.datetime.now(datetime.UTC).date().isoformat(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "load_average_start": list(load_start),
    }
    if load_end is not None:
        out["load_average_end"] = list(load_end)
    out.update({
        "jax": jax.__version__,
        "jaxlib": getattr(jax.lib, "__version__", None)
        or __import__("jaxlib").__version__,
        "scipy": scipy.__version__,
        "numpy": np.__version__,
        "device": str(jax.devices()[0]),
        **extra,
    })  # fmt: skip
    return out
