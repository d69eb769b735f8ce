"""The `jaxcmsd` console script: the one place that picks precision for the command
line. The library (`jaxcmsd/`) never does; this wrapper, like a user's script, runs
`jaxcmsd.cli.main` in 64-bit mode, because `reproduce` is float64 only (in float32
the paper's own experiment cannot be identified, see `jaxcmsd.paper.ReproduceConfig`)
and the other commands' files are written in float64.
"""

import sys


def main(argv=None) -> int:
    """Run `jaxcmsd.cli.main` with 64-bit JAX (scoped to this call), with JAX's
    persistent compilation cache on (`jaxcmsd.enable_compilation_cache`: a per-user
    directory, moved by ``JAXCMSD_CACHE_DIR``, disabled by ``JAXCMSD_CACHE_DIR=off``):
    the second run of a command compiles nothing it compiled before."""
    import jax

    import jaxcmsd
    from jaxcmsd import cli

    jaxcmsd.enable_compilation_cache()

    with jax.enable_x64(True):
        return cli.main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
