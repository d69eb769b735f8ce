"""The paper's numbers, in one place: its printed constants and the settings of the
reproduction's studies, kept apart from the algorithms.

The printed constants are transcribed from the paper as printed, errors included; the
report sets our numbers beside them, and docs/ERRATA.md (notes 3, 4, 9 and 10) says
what is wrong with them. The settings below them are the reproduction's own choices,
each stated once here and used by every study.
"""

import diffrax
import numpy as np
from jaxtyping import Float

import jaxcmsd as jc

__all__ = [
    "A2_COLUMNS",
    "ADAPTIVE_CHANGES",
    "ADAPTIVE_DISTURBANCE_STD",
    "ADAPTIVE_HORIZON_S",
    "ADAPTIVE_LAW",
    "ADAPTIVE_T_CHANGE",
    "ADAPTIVE_X0_EXTENT",
    "CONTROL_CONVENTION",
    "K1",
    "K2",
    "MULTISINE",
    "N_SAMPLES",
    "OBSERVER_QN",
    "OUTPUT_FEEDBACK_TOL",
    "OUTPUT_NOISE_STD",
    "P0",
    "PERTURBED_FIELDS",
    "Q_PAPER",
    "R_PAPER",
    "STATE_NAMES",
    "TABLE2",
    "TABLE3_A",
    "TABLE3_B0",
    "TABLE3_B1_AS_PRINTED",
    "TABLE3_ITERATIONS",
    "TE",
    "THIRD_ORDER_STEP",
    "TUNING_EXTENT",
    "TUNING_HORIZON_S",
    "TUNING_SPREAD",
    "TUNING_U_MAX",
    "X0",
    "table3_matrices",
]

# --- Printed in the paper -------------------------------------------------------

#: The sample time Te (s) of Section IV-A-2/3.
TE = 0.01
#: The number of samples of the identification experiment (Section IV-A-2/3).
N_SAMPLES = 3000
#: The initial state X0 = (x1, Ω1, x2, Ω2) of Section IV-A-2/3.
X0 = (0.7, 0.0, 0.1, 0.0)
#: The names of the four states, in order: positions x1, x2 (m) and velocities Ω1,
#: Ω2 (m/s) of the two masses.
STATE_NAMES = ("x1", "Ω1", "x2", "Ω2")

#: The RLS prior of the paper's identification: ``P0 = 1e6 I``, ``theta0 = 0``.
P0 = 1e6

#: Table II, (MSE, VAF %) per state, as printed.
TABLE2 = {
    "x1": (1.5833e-9, 99.8068),
    "Ω1": (5.9269e-13, 99.9999),
    "x2": (1.1949e-9, 93.7454),
    "Ω2": (1.7374e-10, 99.9608),
}

#: Table III iterations.
TABLE3_ITERATIONS = (1000, 2500, 3000)

#: Table III, A part: a_{r,c} at k = 1000, 2500, 3000. Columns c = 1..4 are A1,
#: c = 5..9 the free A2 columns 1, 2, 3, 4 and 9 (x1·x1, x1·Ω1, x1·x2, x1·Ω2, x2·x1).
#: No a_{3,9} is printed (the printed A2 has a 0 there).
TABLE3_A = {
    "a11": (0.8964, 0.9889, 0.9999),
    "a12": (0.0064, 0.0094, 0.0100),
    "a13": (5.0711e-5, 5.0647e-5, 5.0668e-5),
    "a14": (2.4375e-7, 3.6931e-7, 5.1578e-7),
    "a15": (6.9419e-6, 6.9371e-6, 7.0247e-6),
    "a16": (3.7207e-7, 6.9149e-7, 1.0616e-6),
    "a17": (-3.8943e-6, -3.9178e-6, -4.1106e-6),
    "a18": (-4.4732e-7, -4.6420e-7, -4.9244e-7),
    "a19": (-2.0127e-6, -1.9510e-6, -1.8830e-6),
    "a21": (-0.0116, -0.0128, -0.0136),
    "a22": (0.9858, 0.9978, 0.9988),
    "a23": (0.0088, 0.0096, 0.0099),
    "a24": (5.3704e-5, 9.2341e-5, 1.3632e-4),
    "a25": (9.9317e-4, 0.0010, 0.0010),
    "a26": (1.3510e-4, 2.4317e-4, 3.6300e-4),
    "a27": (-9.2512e-4, -9.3906e-4, -9.8158e-4),
    "a28": (-1.0911e-4, -1.1247e-4, -1.1889e-4),
    "a29": (-1.5265e-4, -1.4477e-4, -1.3337e-4),
    "a31": (9.9534e-5, 9.9533e-5, 9.9535e-5),
    "a32": (7.7758e-8, 1.1050e-7, 1.2859e-7),
    "a33": (0.9889, 0.9987, 0.9999),
    "a34": (0.005, 0.008, 0.01),
    "a35": (-4.8452e-6, -4.8423e-6, -4.8277e-6),
    "a36": (-3.5350e-6, -3.4305e-6, -3.2950e-6),
    "a37": (5.4944e-6, 5.4922e-6, 5.5046e-6),
    "a38": (-7.2677e-7, -6.1974e-7, -5.3975e-7),
    "a41": (0.0186, 0.0190, 0.0196),
    "a42": (5.7104e-5, 5.6609e-5, 5.5627e-5),
    "a43": (-0.0184, -0.0191, -0.0194),
    "a44": (0.9948, 0.9954, 0.9958),
    "a45": (-3.0969e-4, -3.3269e-4, -3.3269e-4),
    "a46": (-2.2553e-4, -2.4861e-4, -2.8341e-4),
    "a47": (0.0008, 0.0010, 0.0011),
    "a48": (9.8465e-4, 1.0059e-3, 8.9020e-4),
    "a49": (-5.6627e-4, -5.5898e-4, -5.3928e-4),
}

#: Table III, B0 part: b0_{r,j} (row r, input j).
TABLE3_B0 = {
    "b0_11": (4.9719e-5, 4.9751e-5, 4.9796e-5),
    "b0_12": (-1.9145e-7, -1.7296e-7, -1.4859e-7),
    "b0_21": (0.005, 0.008, 0.01),
    "b0_22": (3.2638e-4, 3.2440e-4, 3.2376e-4),
    "b0_31": (7.3450e-8, 4.6762e-8, 2.2880e-8),
    "b0_32": (1.0049e-4, 1.0046e-4, 1.0042e-4),
    "b0_41": (-2.2969e-5, -2.9023e-5, -3.5136e-5),
    "b0_42": (0.0190, 0.0194, 0.0198),
}

#: Table III, B1 part, *as printed*: the rows are garbled (b^2_23 appears twice, most
#: entries are missing), so they are kept as a list of (printed label, values) and
#: never assembled into a matrix (docs/ERRATA.md, note 10). Label "b1_rc" multiplies
#: u1·X_c in row r, "b2_rc" multiplies u2·X_c.
TABLE3_B1_AS_PRINTED = (
    ("b1_11", (1.4001e-6, 1.2392e-6, 1.1519e-6)),
    ("b1_12", (6.3145e-6, 6.4188e-6, 6.5700e-6)),
    ("b1_13", (4.2077e-7, 3.0541e-7, 3.0630e-7)),
    ("b1_21", (1.8451e-4, 1.6802e-4, 1.6751e-4)),
    ("b1_22", (9.2558e-5, 8.0139e-5, 7.7278e-5)),
    ("b1_23", (-8.0191e-5, -6.8981e-5, -6.3339e-5)),
    ("b1_31", (1e-6, 2e-6, 2e-6)),
    ("b1_32", (3e-7, 4e-7, 5e-7)),
    ("b1_41", (3.8e-4, 4.2e-4, 4.4e-4)),
    ("b1_42", (6.4e-5, 7.2e-5, 8.2e-5)),
    ("b2_11", (-6.17e-6, -5.63e-6, -5.64e-6)),
    ("b2_12", (-6.17e-6, -5.63e-6, -5.47e-6)),
    ("b2_21", (5.09e-8, 1.42e-7, 1.44e-7)),
    ("b2_23", (-1e-3, -1.18e-3, -1.3e-3)),
    ("b2_22", (-2e-4, -3e-4, -4e-4)),
    ("b2_23", (1.54e-5, 1.86e-5, 1.82e-5)),
    ("b2_31", (3.82e-6, 4.3e-6, 4.45e-6)),
    ("b2_32", (6.86e-7, 8.46e-7, 1e-6)),
    ("b2_41", (6e-4, 7.5e-4, 9e-4)),
    ("b2_42", (0.5e-4, 1.5e-4, 2e-4)),
)

#: The printed DLQR gain K1, eq. (23), shape (2, 4).
K1 = np.array(
    [
        [8.2253, 10.2009, 0.7640, -0.0844],
        [0.9997, 0.1870, 8.1414, 9.2730],
    ]
)

#: The printed K2, eq. (23), shape (2, 16) (printed transposed).
K2 = np.array(
    [
        [-0.2407, -0.1001, 0.1504, 0.0119, -0.1708, -0.0791, 0.0645, 0.0,
         0.0003, -0.0059, 0.0048, 0.0, 0.0014, 0.0007, -0.0005, 0.0],
        [0.0139, 0.0322, -0.0529, -0.0044, -0.0004, 0.0034, 0.0, 0.0,
         0.0106, 0.1479, 0.0004, 0.0, -0.0190, 0.1685, 0.0005, 0.0],
    ]
)  # fmt: skip

#: A2 columns (0-based) of the paper's structure, eq. (22).
A2_COLUMNS = (0, 1, 2, 3, 8)


def table3_matrices(
    k: int = 3000,
) -> tuple[
    Float[np.ndarray, "4 4"], Float[np.ndarray, "4 16"], Float[np.ndarray, "4 2"]
]:
    """A1 `(4, 4)`, A2 `(4, 16)` and B0 `(4, 2)` assembled from Table III at
    iteration `k` (one of 1000, 2500, 3000); a_{3,9} is taken as 0, as printed. B1
    cannot be assembled (see `TABLE3_B1_AS_PRINTED`)."""
    j = TABLE3_ITERATIONS.index(k)
    a1 = np.array([[TABLE3_A[f"a{r}{c}"][j] for c in range(1, 5)] for r in range(1, 5)])
    a2 = np.zeros((4, 16))
    for r in range(1, 5):
        for c, col in zip(range(5, 10), A2_COLUMNS):
            a2[r - 1, col] = TABLE3_A.get(f"a{r}{c}", (0.0, 0.0, 0.0))[j]
    b0 = np.array([[TABLE3_B0[f"b0_{r}{c}"][j] for c in (1, 2)] for r in range(1, 5)])
    return a1, a2, b0


# --- The reproduction's settings (not printed) -------------------------------------

#: The state weight ``Q = I4`` of the LQR design that reproduces the printed K1: the
#: paper does not give its weights, and only ``Q/R = 100`` matters (docs/ERRATA.md,
#: note 5).
Q_PAPER = np.eye(4)
#: The input weight ``R = 0.01 I2`` that goes with `Q_PAPER`.
R_PAPER = 0.01 * np.eye(2)

#: The plant convention of every closed loop (control and tuning studies): the one
#: Table III was identified on (docs/ERRATA.md, note 4), so that the printed gains act
#: on the plant they were made for.
CONTROL_CONVENTION = "table3"

#: The persistently exciting input used beyond the paper: a random-phase multisine
#: per channel (chosen so that both mass conventions stay well inside the springs'
#: wells: max |x| < 0.9 m).
MULTISINE = dict(n_tones=39, f_max=3.0, amplitude=0.5)

#: The tuning study: inputs saturated at ``|u_i| <= TUNING_U_MAX`` (N), initial
#: displacements uniform in ``+-TUNING_EXTENT`` (m) at rest, a horizon of
#: ``TUNING_HORIZON_S`` (s); its robust objective draws the plant parameters
#: `PERTURBED_FIELDS` (both masses, both linear stiffnesses) within
#: ``+-TUNING_SPREAD`` of nominal.
TUNING_U_MAX = 5.0
#: The tuning study's initial displacements: uniform in ``+-TUNING_EXTENT`` (m), at
#: rest.
TUNING_EXTENT = 2.0
#: The tuning study's horizon (s).
TUNING_HORIZON_S = 10.0
#: The tuning study's robust objective: the `PERTURBED_FIELDS` drawn within
#: ``+-TUNING_SPREAD`` (relative) of nominal.
TUNING_SPREAD = 0.2
#: The plant parameters the tuning study's robust objective perturbs: both masses
#: and both linear stiffnesses.
PERTURBED_FIELDS = ("m1", "m2", "k1", "k2")

#: Output feedback (LQG): the sensor measures the displacements x1, x2 with Gaussian
#: noise of `OUTPUT_NOISE_STD` (m); the observer's design covariances are
#: ``QN = OBSERVER_QN I4`` (the model's error per sample, mostly the cubic terms a
#: linear prediction misses) and ``RN = OUTPUT_NOISE_STD^2 I2``. A run counts as
#: held when ``max |x_N| <= OUTPUT_FEEDBACK_TOL`` (the measurement noise keeps the
#: loop from the state-feedback runs' 1e-3, for both kinds of feedback alike).
OUTPUT_NOISE_STD = 0.01
OBSERVER_QN = 1e-4
OUTPUT_FEEDBACK_TOL = 0.05

#: Adaptive control: the Table III plant changes at ``t = ADAPTIVE_T_CHANGE`` s (second
#: mass doubled, or first spring 30 % weaker) under white process noise held per
#: sample (std `ADAPTIVE_DISTURBANCE_STD` N on each force), from initial states
#: uniform in ``+-ADAPTIVE_X0_EXTENT`` on every coordinate, over
#: `ADAPTIVE_HORIZON_S`; the adaptive law's settings are `ADAPTIVE_LAW`.
ADAPTIVE_T_CHANGE = 10.0
ADAPTIVE_HORIZON_S = 30.0
ADAPTIVE_DISTURBANCE_STD = 0.05
ADAPTIVE_X0_EXTENT = 0.5
ADAPTIVE_CHANGES = {"m2 doubled": ("m2", 2.0), "k1 30 % weaker": ("k1", 0.7)}
ADAPTIVE_LAW = dict(
    forgetting=0.998,
    p0=1.0,
    dither=0.02,
    forgetting_mode="directional",
    redesign_every=50,
)

#: One fixed Bosh3 (third-order, 4 vector-field evaluations) step per sample: the
#: integrator of the gray-box coverage replicates, the tuning study and the region of
#: attraction, in place of one Tsit5 step (fifth-order, 7 evaluations), because it
#: takes less time and changes none of their findings: the coverage replicates take
#: the same steps for data and fits, so the estimates stay consistent; the region of
#: attraction's fractions are unchanged (tests/test_control.py pins two at the
#: report's sizes); the tuning study's costs move far less than the improvements it
#: compares (a Bosh3 step is within 1e-6 of the adaptive default on the runs of
#: tests/test_tuning.py).
THIRD_ORDER_STEP = jc.Integrator.fixed_step(diffrax.Bosh3())
