"""The `jaxcmsd reproduce` pipeline: run the paper's study stage by stage and write
the data, the figures and `report.json` into one folder."""

import dataclasses
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._experiments import PAPER_X0, paper_experiment
from ._io import save_json, save_npz
from ._plant import CMSDParams


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """What `jaxcmsd reproduce` runs. `quick` shrinks every stage for smoke tests."""

    quick: bool = False
    precision: str = "float64"
    n_samples: int = 3000
    dt: float = 0.01
    x0: tuple = PAPER_X0

    def __post_init__(self):
        if self.precision not in ("float32", "float64"):
            raise ValueError(
                f"precision must be 'float32' or 'float64', got {self.precision!r}"
            )
        if self.quick:
            object.__setattr__(self, "n_samples", min(self.n_samples, 500))


class _Stages:
    """Prints each stage as it starts and ends, with its time; keeps the timings."""

    def __init__(self, stream):
        self.timings = {}
        self.stream = stream

    def run(self, name, fn, *args, **kwargs):
        print(f"[jaxcmsd] {name} ...", end="", flush=True, file=self.stream)
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        out = jax.block_until_ready(out)
        elapsed = time.perf_counter() - start
        self.timings[name] = round(elapsed, 3)
        print(f" done in {elapsed:.2f} s", flush=True, file=self.stream)
        return out


def _versions():
    import diffrax
    import equinox
    import optax

    from . import __version__

    return {
        "jaxcmsd": __version__,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "default_float": str(jax.numpy.asarray(0.0).dtype),
    }


def _params_json(params: CMSDParams) -> dict:
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}


def reproduce(
    out_dir, config: ReproduceConfig = ReproduceConfig(), stream=None
) -> dict:
    """Run the pipeline and write its files into `out_dir`; return the report dict.

    Files: ``paper_experiment_<convention>.npz`` (states, inputs, dt, parameters),
    ``fig_open_loop.png`` and ``report.json``.
    """
    stream = sys.stdout if stream is None else stream
    dtype = jnp.dtype(config.precision)
    if jnp.asarray(0.0, dtype).dtype != dtype:
        raise ValueError(
            "precision float64 needs 64-bit JAX: run inside `with jax.enable_x64(True)`"
            " or set JAX_ENABLE_X64=1"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stages = _Stages(stream)
    start = time.perf_counter()

    datasets = {}
    experiment = {}
    for convention in ("printed", "table3"):
        params = CMSDParams.paper(convention)
        data = stages.run(
            f"paper experiment ({convention} convention)",
            paper_experiment,
            params,
            n_samples=config.n_samples,
            dt=config.dt,
            x0=config.x0,
            dtype=dtype,
        )
        datasets[convention] = data
        fname = f"paper_experiment_{convention}.npz"
        save_npz(
            out / fname,
            {"states": data.states, "inputs": data.inputs, "dt": data.dt},
            meta={"convention": convention, "params": _params_json(params)},
        )
        states = np.asarray(data.states)
        experiment[convention] = {
            "params": _params_json(params),
            "file": fname,
            "max_abs_state": np.max(np.abs(states), axis=0).tolist(),
            "final_state": states[-1].tolist(),
        }

    from ._plots import plot_open_loop

    stages.run(
        "figure: open loop",
        plot_open_loop,
        {f"{c} convention": d for c, d in datasets.items()},
        out / "fig_open_loop.png",
    )
    stages.timings["total"] = round(time.perf_counter() - start, 3)
    report = {
        "experiment": experiment,
        "figures": {"open_loop": "fig_open_loop.png"},
        "timings": stages.timings,
        "versions": _versions(),
        "config": dataclasses.asdict(config),
    }
    save_json(out / "report.json", report)
    print(f"[jaxcmsd] wrote {out / 'report.json'}", file=stream)
    return report
