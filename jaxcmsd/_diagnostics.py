"""Identifiability of a regressor: numerical rank, conditioning, and which columns are
(nearly) collinear, said in the model's own terms.

The paper's experiment drives both inputs with the same sine (u2 = 0.6 u1), and its
structure holds x1 x2 twice (A2 columns 3 and 9): its 19-column regressor has rank 13
(docs/ERRATA.md, note 7). Least squares then returns *one* of infinitely many parameter
vectors that fit the data equally well; the split of the input gain between the u1 and
u2 columns (B0) is fixed by the prior (P0, theta0), not by the data, so an LQR designed
on that B0 rests on numbers the experiment never measured.
"""

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Real


@dataclasses.dataclass(frozen=True)
class CollinearGroup:
    """Columns that are (nearly) linearly dependent.

    **Fields:** `columns`, the column indices; `names`, their names; `relation`, a
    readable statement ("u2 = 0.6·u1", "x1·x2 appears twice", or a linear relation);
    `coefficients`, the null vector on `columns` (unit norm on the scaled columns).
    """

    columns: tuple[int | np.integer, ...]
    names: tuple[str, ...]
    relation: str
    coefficients: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class RegressorDiagnostics:
    """What `regressor_diagnostics` finds.

    **Fields:** `n_columns`; `rank`, the numerical rank; `condition`, the 2-norm
    condition number of the column-scaled regressor (inf if rank deficient);
    `singular_values` of the scaled regressor (largest first); `collinear_groups`,
    a list of `CollinearGroup`; `warnings`, readable sentences (empty when the
    regressor has full rank).
    """

    n_columns: int
    rank: int
    condition: float
    singular_values: tuple[float, ...]
    collinear_groups: tuple[CollinearGroup, ...]
    warnings: tuple[str, ...]

    @property
    def full_rank(self) -> bool:
        return self.rank == self.n_columns

    def to_json(self) -> dict[str, Any]:
        """This result as plain Python values (dicts, lists, numbers), ready for
        `json.dump`."""
        return {
            "n_columns": self.n_columns,
            "rank": self.rank,
            "condition": self.condition if np.isfinite(self.condition) else "inf",
            "singular_values": list(self.singular_values),
            "collinear_groups": [
                {
                    "columns": list(g.columns),
                    "names": list(g.names),
                    "relation": g.relation,
                }
                for g in self.collinear_groups
            ],
            "warnings": list(self.warnings),
        }


def _fmt(c: float) -> str:
    return f"{c:.4g}"


def regressor_diagnostics(
    regressors: Real[ArrayLike, "N p"],
    names: Sequence[str] | None = None,
    *,
    rtol: float | None = None,
    corr_tol: float = 1e-8,
) -> RegressorDiagnostics:
    """Numerical rank, condition number and collinear column groups of a regressor.

    Columns are scaled to unit norm first, so the answers do not depend on units. The
    rank counts singular values above ``rtol * s_max`` (default
    ``max(N, p) * eps``). Pairs of columns that are proportional (|cosine| within
    `corr_tol` of 1) are reported as "a = c·b" or "appears twice"; what rank
    deficiency remains is reported as linear relations from the null space.
    Runs in NumPy (a reporting tool, not for use under `jit`).

    **Arguments:**

    - `regressors`: shape `(N, p)`.
    - `names`: `p` column names (e.g. `Structure.column_names()`), default `c0..`.
    - `rtol`: relative singular-value threshold for the rank.
    - `corr_tol`: tolerance for "proportional".

    **Returns:** a `RegressorDiagnostics`.
    """
    x = np.asarray(regressors, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"regressors must have shape (N, p), got {x.shape}")
    n, p = x.shape
    names = [f"c{j}" for j in range(p)] if names is None else list(names)
    if len(names) != p:
        raise ValueError(f"names has {len(names)} entries for {p} columns")
    norms = np.linalg.norm(x, axis=0)
    zero = norms == 0
    xs = x / np.where(zero, 1.0, norms)
    s = np.linalg.svd(xs, compute_uv=False)
    rtol = max(n, p) * np.finfo(np.float64).eps if rtol is None else rtol
    rank = int(np.sum(s > rtol * s[0])) if s.size else 0
    condition = float(s[0] / s[-1]) if rank == p and s[-1] > 0 else float("inf")

    groups: list[CollinearGroup] = []
    explained = 0
    for j in np.nonzero(zero)[0]:
        groups.append(
            CollinearGroup((int(j),), (names[j],), f"{names[j]} is zero", (1.0,))
        )
        explained += 1
    # Proportional pairs, each column attached to its first proportional partner.
    cos = xs.T @ xs
    taken = set(np.nonzero(zero)[0].tolist())
    for a in range(p):
        if a in taken:
            continue
        for b in range(a + 1, p):
            if b in taken or abs(abs(cos[a, b]) - 1) > corr_tol:
                continue
            c = float(x[:, b] @ x[:, a] / (x[:, a] @ x[:, a]))
            if names[a] == names[b] or (
                abs(c - 1) < 1e-9 and _same_monomial(names[a], names[b])
            ):
                relation = f"{names[a]} appears twice"
            else:
                relation = f"{names[b]} = {_fmt(c)}·{names[a]}"
            groups.append(
                CollinearGroup((a, b), (names[a], names[b]), relation, (c, -1.0))
            )
            taken.add(b)
            explained += 1
    # Whatever deficiency the pairs do not explain: relations from the null space.
    if p - rank > explained:
        _, _, vt = np.linalg.svd(xs)
        keep = [j for j in range(p) if j not in taken]
        for v in vt[rank:][: p - rank - explained]:
            idx = [j for j in np.argsort(-np.abs(v)) if abs(v[j]) > 1e-3 and j in keep]
            if not idx:
                continue
            terms = " + ".join(
                f"{_fmt(v[j] / norms[j] if norms[j] else v[j])}·{names[j]}" for j in idx
            )
            groups.append(
                CollinearGroup(
                    tuple(idx),
                    tuple(names[j] for j in idx),
                    f"{terms} ≈ 0",
                    tuple(float(v[j]) for j in idx),
                )
            )

    warnings = []
    if rank < p:
        warnings.append(
            f"the regressor has numerical rank {rank} of {p}: the parameters are not "
            "identifiable from these data (the estimate along the null space is set by "
            "the prior P0, theta0, not by the data)"
        )
        warnings += [f"collinear: {g.relation}" for g in groups]
    elif condition > 1e8:
        warnings.append(f"the regressor is ill-conditioned (condition {condition:.3g})")
    return RegressorDiagnostics(
        p, rank, condition, tuple(float(v) for v in s), tuple(groups), tuple(warnings)
    )


def _same_monomial(a: str, b: str) -> bool:
    return sorted(a.split("·")) == sorted(b.split("·"))
