"""The `jaxcmsd` console script: the one place that picks precision for the command
line. The library (`jaxcmsd/`) never does; this wrapper, like a user's script, runs
`jaxcmsd.cli.main` in 64-bit mode, because `reproduce` is float64 only (in float32
the paper's own experiment cannot be identified, see `jaxcmsd.paper.ReproduceConfig`)
and the other commands' files are written in float64.
"""

import os
import sys

INTERRUPTED = 130


def main(argv=None) -> int:
    """Run `jaxcmsd.cli.main` with 64-bit JAX (scoped to this call), with JAX's
    persistent compilation cache on (`jaxcmsd.enable_compilation_cache`: a per-user
    directory, moved by ``JAXCMSD_CACHE_DIR``, disabled by ``JAXCMSD_CACHE_DIR=off``):
    the second run of a command compiles nothing it compiled before; and with
    XLA's faster CPU compiles (`jaxcmsd.faster_cpu_compiles`, turned off by
    ``JAXCMSD_FAST_COMPILE=off``)."""
    import jax

    import jaxcmsd
    from jaxcmsd import cli

    with cli.one_line_warnings("jaxcmsd"):  # e.g. a cache directory not writable
        jaxcmsd.faster_cpu_compiles()
        jaxcmsd.enable_compilation_cache()

    with jax.enable_x64(True):
        code = cli.main(argv)
    if code == INTERRUPTED:
        # Ctrl-C can arrive while XLA still runs work dispatched asynchronously (a
        # sweep's chunk, whose run-time checks call back into Python). Letting the
        # interpreter shut down under it crashed the process now and then (SIGSEGV
        # instead of exit code 130). Nothing is left to clean up at this point: an
        # interrupted command has already removed its partial outputs
        # (`jaxcmsd.cli.main`), so the process ends here, without the interpreter's
        # teardown.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
