import jax
import pytest

# The library never touches precision; the tests choose float64 and pass float32
# arrays explicitly where float32 behaviour is under test.
jax.config.update("jax_enable_x64", True)


@pytest.fixture
def key():
    return jax.random.key(1234)
