# Core: the DARE, under the checks (the hook must reach it).
import numpy as np

import jaxcmsd

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.0], [0.1]])
P = jaxcmsd.solve_dare(A, B, np.eye(2), np.eye(1))
assert P.shape == (2, 2)
