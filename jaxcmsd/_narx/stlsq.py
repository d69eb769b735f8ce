"""Structure selection by sequentially thresholded least squares (STLSQ): refit,
drop the terms whose scaled coefficients are below a threshold, repeat.
"""

import jax.numpy as jnp
import numpy as np

from .._data import IODataset
from .least_squares import _lstsq, _scaled, _warn_if_undetermined
from .model import NARXModel
from .structure import NARXStructure, _check_io


def stlsq(
    data: IODataset,
    structure: NARXStructure,
    *,
    threshold: float,
    max_iterations: int = 20,
) -> NARXModel:
    """Sequentially thresholded least squares (the sparse regression of SINDy, as
    PySINDy's `STLSQ`): fit, drop the terms whose scaled coefficient is below
    `threshold`, refit on the rest, until nothing changes.

    The coefficients are compared on a common scale: coefficient times the RMS of
    its regressor column divided by the RMS of the output, i.e. the term's
    contribution to the output in units of the output's size (PySINDy thresholds the
    raw coefficients, or those of normalised columns with `normalize_columns`; the
    scale here also makes the threshold independent of the output's units). A term
    is kept if it matters for any output.

    **Arguments:** `data`, `structure` as `fit_narx`; `threshold` >= 0;
    `max_iterations` >= 1.

    **Returns:** the `NARXModel` on the kept terms (least-squares coefficients).

    **Warns:** as `fit_narx`, for the kept terms.

    **Raises:** `ValueError` for a negative `threshold`, or if no term survives it.
    """
    _check_io(data, structure, "stlsq")
    if not float(threshold) >= 0:
        raise ValueError(f"stlsq: threshold must be >= 0, got {threshold}")
    if int(max_iterations) < 1:
        raise ValueError(f"stlsq: max_iterations must be >= 1, got {max_iterations}")
    phi, y = structure.regressors(data)
    scaled, col = _scaled(phi)
    y_rms = jnp.sqrt(jnp.mean(y**2, axis=0))
    y_rms = np.asarray(jnp.where(y_rms > 0, y_rms, 1.0))
    keep = np.arange(structure.n_terms)
    for _ in range(int(max_iterations)):
        theta = np.asarray(_lstsq(scaled[:, keep], y)[0])  # of the scaled columns
        big = np.any(np.abs(theta) / y_rms >= float(threshold), axis=1)
        if not big.any():
            raise ValueError(
                f"stlsq: no term has a scaled coefficient >= threshold = {threshold}"
            )
        if big.all():
            break
        keep = keep[big]
    shape = ("stlsq", len(keep), phi.shape[0], structure.max_lag)
    _warn_if_undetermined(*shape)
    theta, rank = _lstsq(phi[:, keep], y)
    _warn_if_undetermined(*shape, rank)
    return NARXModel(structure.select(keep), theta)
