"""Work around an XLA:CPU deadlock seen with jaxlib 0.10.

Some vmapped `lax.scan` programs of this library (batched RLS followed by a
reduction) never return under XLA's concurrency-optimised CPU scheduler: the host
thread waits forever with all cores idle. Turning that scheduler off fixes it. The
flag only takes effect if set before JAX initialises its CPU backend, which happens
at the first computation, not at import; so importing jaxcmsd early is enough. A
user's own setting of the flag wins, and ``JAXCMSD_KEEP_XLA_FLAGS=1`` opts out.
"""

import os as _os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if not _os.environ.get("JAXCMSD_KEEP_XLA_FLAGS") and (
    "concurrency_optimized_scheduler" not in _os.environ.get("XLA_FLAGS", "")
):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
