"""The gray-box study of the report (``report.json`` key ``greybox``): Table I's
physical parameters recovered from the paper's experiment by simulation error
(`jaxcmsd.fit_parameters`), their uncertainty checked by Monte-Carlo, and the plant
that the paper's own Table III model implies."""

import dataclasses
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd as jc
from jaxcmsd.systems import CMSDParams

from ._constants import TE, THIRD_ORDER_STEP, X0, table3_matrices
from ._experiment import paper_experiment

__all__ = ["GreyboxStudy", "greybox_study"]

FIELDS = ("m1", "m2", "k1", "k2", "delta1", "delta2", "mu1", "mu2")
#: The start of every recovery: each parameter 30 % above Table I.
START_FACTOR = 1.3
#: Measurement noise (m and m/s, every state) of the noisy fits and the coverage study.
NOISE_STD = 0.01
#: Samples of each coverage replicate (the paper's input and initial state).
COVERAGE_SAMPLES = 1000
_Z95 = 1.959964
#: The integrator of the recovery and Table III fits: one Dopri8 step per sample
#: interval. The data come from the default adaptive integrator; at Te = 0.01 s one
#: eighth-order step reproduces them to rounding (the recovery errors, ~1e-14, show
#: it) and compiles much faster than the adaptive loop. diffrax's step (its stage
#: loop), not the unrolled stages: 13 unrolled copies of the plant under the fits'
#: forward-mode Jacobians and the coverage vmap compile for longer than they save.
_STEP = jc.Integrator.fixed_step(diffrax.Dopri8(), unroll_stages=False)


def _values(params: CMSDParams) -> np.ndarray:
    return np.array([float(getattr(params, f)) for f in FIELDS])


def _fit(guess, data, **kw):
    # Every field is positive in Table I except none: all are fitted positive (the
    # masses must be; the others keep their sign, which the data do not dispute).
    return jc.fit_parameters(guess, data, free=FIELDS, positive=FIELDS, **kw)


@dataclasses.dataclass(frozen=True)
class Recovery:
    """Noise-free recovery of Table I in one mass convention."""

    convention: str
    true: dict
    fitted: dict
    max_relative_error: float
    status: str
    steps: int
    seconds: float

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class NoisyFit:
    """One noisy experiment (the coverage study's first replicate): estimates
    with their nominal 95 % intervals."""

    noise_std: float
    true: dict
    estimate: dict
    stderr: dict
    inside_95: dict
    status: str

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Coverage:
    """How often the nominal 95 % intervals contain the truth over replicates."""

    replicates: int
    samples: int
    noise_std: float
    coverage: dict
    spread_over_stderr: dict
    failed: int
    seconds: float

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class ImpliedPlant:
    """The CMSD that best explains trajectories of the paper's Table III model."""

    start: dict
    fitted: dict
    stderr: dict
    rms_state_error: list
    weak_directions: list
    status: str
    finding: str

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class GreyboxStudy:
    recovery: dict
    noisy: NoisyFit
    coverage: Coverage
    table3_plant: ImpliedPlant

    def to_json(self) -> dict:
        return {
            "recovery": {c: r.to_json() for c, r in self.recovery.items()},
            "noisy": self.noisy.to_json(),
            "coverage": self.coverage.to_json(),
            "table3_plant": self.table3_plant.to_json(),
            "method": (
                "jaxcmsd.fit_parameters: Levenberg-Marquardt (optimistix) on the "
                "simulation error of the CMSD integrated by diffrax (one Dopri8 step "
                "per sample for the recoveries and the Table III plant, one Bosh3 "
                "step for the coverage replicates), Jacobian by forward-mode "
                "differentiation; all eight fields fitted through a "
                "log transform (positive); covariance s^2 (J^T J)^-1."
            ),
        }


def _named(values) -> dict:
    return {f: float(v) for f, v in zip(FIELDS, np.asarray(values))}


def _stderr_json(stderr: dict) -> dict:
    """Standard errors for JSON: an undetermined parameter's (infinite) is null."""
    return {f: float(stderr[f]) if np.isfinite(stderr[f]) else None for f in FIELDS}


def _recovery(convention: str, n_samples: int, dtype) -> Recovery:
    true = CMSDParams.paper(convention)
    data = paper_experiment(convention=convention, n_samples=n_samples, dtype=dtype)
    guess = jc.replace_params(
        true, {f: START_FACTOR * getattr(true, f) for f in FIELDS}
    )
    start = time.perf_counter()
    fit = _fit(guess, data, integrator=_STEP)
    values = np.asarray(fit.values)
    seconds = time.perf_counter() - start
    return Recovery(
        convention=convention,
        true=_named(_values(true)),
        fitted=_named(values),
        max_relative_error=float(np.max(np.abs(values / _values(true) - 1))),
        status=str(jc.status_name(fit.status)),
        steps=int(fit.num_steps),
        seconds=round(seconds, 3),
    )


def _coverage(replicates: int, n_samples: int, dtype, key) -> tuple[Coverage, NoisyFit]:
    true = CMSDParams.paper()
    # The same fixed steps for data and fits: the covariance is under test, not the
    # integrator (see THIRD_ORDER_STEP).
    integrator = THIRD_ORDER_STEP
    clean = paper_experiment(n_samples=n_samples, dtype=dtype, integrator=integrator)

    def one(k, clean, start):
        noisy = clean.states + NOISE_STD * jax.random.normal(
            k, clean.states.shape, dtype
        )
        data = jc.Dataset(noisy, clean.inputs, clean.dt)
        return _fit(
            start, data, fit_x0=True, integrator=integrator, rtol=1e-7, atol=1e-9
        )

    start = time.perf_counter()
    # The experiment and the start are arguments, not closed-over constants (XLA
    # constant-folds through constants, a much slower compile).
    batch = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
    fits = batch(jax.random.split(key, replicates), clean, true)
    values = np.asarray(fits.values)
    seconds = time.perf_counter() - start
    ok = ~np.asarray(jc.run_failed(fits.status))
    se_all = np.sqrt(np.diagonal(np.asarray(fits.covariance), axis1=1, axis2=2))
    se = se_all[ok]
    inside = np.abs(values[ok] - _values(true)) <= _Z95 * se
    spread = values[ok].std(axis=0) / se.mean(axis=0)
    coverage = Coverage(
        replicates=replicates,
        samples=n_samples,
        noise_std=NOISE_STD,
        coverage=_named(inside.mean(axis=0)),
        spread_over_stderr=_named(spread),
        failed=int((~ok).sum()),
        seconds=round(seconds, 3),
    )
    # The first replicate, shown with its intervals (read by NumPy: indexing each of
    # the fits' arrays with JAX compiled a program per shape).
    se0 = dict(zip(fits.names, se_all[0].tolist()))
    est, truth = _named(values[0]), _named(_values(true))
    noisy = NoisyFit(
        noise_std=NOISE_STD,
        true=truth,
        estimate=est,
        stderr=_stderr_json(se0),
        inside_95={f: bool(abs(est[f] - truth[f]) <= _Z95 * se0[f]) for f in FIELDS},
        status=str(jc.status_name(int(np.asarray(fits.status)[0]))),
    )
    return coverage, noisy


def _table3_plant(n_samples: int, dtype) -> ImpliedPlant:
    a1, a2, b0 = (jnp.asarray(m, dtype) for m in table3_matrices(3000))
    # B1 is garbled in print (docs/ERRATA.md): the model is A1, A2, B0, as the
    # paper's own closed-loop gains use it.
    model = jc.PolynomialModel([a1, a2], [b0])
    u = jc.paper_input(n_samples, TE, dtype)
    states = model.simulate(jnp.asarray(X0, dtype), u)
    start = CMSDParams.paper("printed")
    fit = _fit(start, jc.Dataset(states, u, TE), integrator=_STEP)
    fitted = _named(fit.values)
    se = fit.stderr
    finding = (
        f"The Table III model behaves like a CMSD with m2 = {fitted['m2']:.3f} "
        f"(se {se['m2']:.1g}) and m1 = {fitted['m1']:.3f}: the printed equations "
        "with m2 = 2 do not produce it, the errata's mass convention (the second "
        "equation multiplied by m2, i.e. m2 = 0.5) does. The cubic coefficients "
        f"come out mu1 = {fitted['mu1']:.3g} and mu2 = {fitted['mu2']:.3g} (Table "
        "I: 1/6 and 0.1); the Table III model has quadratic, not cubic, terms "
        "(eq. (22)), so what it implies about the cubic springs is not a "
        "measurement of them."
    )
    return ImpliedPlant(
        start=_named(_values(start)),
        fitted=fitted,
        stderr=_stderr_json(se),
        rms_state_error=np.asarray(fit.rmse).tolist(),
        weak_directions=fit.identifiability.weak(),
        status=str(jc.status_name(fit.status)),
        finding=finding,
    )


def greybox_study(n_samples: int, replicates: int, dtype, seed: int) -> GreyboxStudy:
    """The study: recovery in both conventions, a noisy fit, the coverage of its
    intervals over `replicates` noisy experiments (seeded by `seed`, as the test
    suite's coverage test), the plant Table III implies."""
    n_cov = min(COVERAGE_SAMPLES, n_samples)
    coverage, noisy = _coverage(replicates, n_cov, dtype, jax.random.key(seed))
    return GreyboxStudy(
        recovery={c: _recovery(c, n_samples, dtype) for c in ("printed", "table3")},
        noisy=noisy,
        coverage=coverage,
        table3_plant=_table3_plant(n_samples, dtype),
    )
