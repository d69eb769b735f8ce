"""Run status codes shared by every simulation and rollout.

A run never reports failure by returning ``inf``/``NaN``: it returns an integer status
alongside finite (held) states, so that a vmapped sweep can flag the members that failed
and carry on with the others (the pattern of diffrax's ``RESULTS``).
"""

import numpy as np

#: The run finished normally.
SUCCESS = 0
#: A state left the escape box ``max |x_i| <= escape_radius`` (the softening springs of
#: eq. (21) lose their restoring force beyond |x1| ~ 1.55 m and the masses run away).
ESCAPED = 1
#: The ODE solver failed (maximum number of steps reached or step size underflow).
SOLVER_FAILED = 2
#: A non-finite value appeared in the state or the input.
NONFINITE = 3
#: Closed loops only: the run stayed bounded and finite but its final state is not
#: within the convergence tolerance (not stabilised in the horizon). A closed loop
#: that does converge reports `SUCCESS`; one that diverges reports `ESCAPED`.
NOT_CONVERGED = 4

STATUS_NAMES = {
    SUCCESS: "success",
    ESCAPED: "escaped",
    SOLVER_FAILED: "solver_failed",
    NONFINITE: "nonfinite",
    NOT_CONVERGED: "not_converged",
}


def status_name(code) -> str | np.ndarray:
    """The name of a status code, or an array of names for an array of codes.

    **Arguments:**

    - `code`: an integer status (Python int or array of any shape) as returned by
      [`jaxcmsd.simulate_plant`][] with `return_status=True`.

    **Returns:** `"success"`, `"escaped"`, `"solver_failed"`, `"nonfinite"` or
    `"not_converged"` (a NumPy array of such strings for array input).

    **Raises:** `ValueError` for a code that is not one of the above.
    """
    arr = np.asarray(code)
    unknown = set(np.unique(arr).tolist()) - set(STATUS_NAMES)
    if unknown:
        raise ValueError(f"unknown status code(s) {sorted(unknown)}")
    if arr.ndim == 0:
        return STATUS_NAMES[int(arr)]
    return np.vectorize(STATUS_NAMES.__getitem__, otypes=[object])(arr)
