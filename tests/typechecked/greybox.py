# Gray-box fitting: both shooting strategies, the identifiability, the result's
# derived values; float64 NumPy data and float32 JAX data.
import jax
import jax.numpy as jnp
import numpy as np

import jaxcmsd
from jaxcmsd.systems import Duffing

fixed = jaxcmsd.Integrator.fixed_step()
truth = Duffing(c=0.3, k=1.0, alpha=0.2)
u = np.asarray(
    jaxcmsd.multisine(jax.random.key(0), 120, 0.05, n_channels=1, f_max=4.0, n_tones=6)
)
states = np.asarray(
    jaxcmsd.simulate_plant(truth, np.zeros(2), u, 0.05, integrator=fixed)
)
data = jaxcmsd.Dataset(states, u, 0.05)
guess = Duffing(c=0.25, k=1.2, alpha=0.2)
fit = jaxcmsd.fit_parameters(
    guess, data, free=("c", "k"), positive=("k",), max_steps=5, integrator=fixed,
    shooting=jaxcmsd.SingleShooting(),
)  # fmt: skip
assert fit.values.shape == (2,) and fit.correlation.shape == (2, 2)
assert set(fit.stderr) == {"c", "k"} and set(fit.intervals()) == {"c", "k"}
ident = fit.identifiability
assert int(ident.rank()) == 2 and float(ident.condition) >= 1.0
assert isinstance(ident.weak(), list) and ident.to_json()["names"] == ["c", "k"]
io = jaxcmsd.IODataset(
    jnp.asarray(states[:-1, :1], jnp.float32), jnp.asarray(u, jnp.float32), 0.05
)
shot = jaxcmsd.fit_parameters(
    guess, io, free=("c", "k"), measure=(0,), x0=np.zeros(2), fit_x0=True,
    shooting=jaxcmsd.MultipleShooting(20, continuity=50.0), max_steps=3,
    integrator=fixed,
)  # fmt: skip
assert shot.values.dtype == jnp.float32 and shot.x0.shape == (2,)
assessed = jaxcmsd.parameter_identifiability(truth, data, free=("c", "k", "alpha"))
assert assessed.singular_values.shape == (3,)
