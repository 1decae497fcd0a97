"""The `prioqp` console script.

    prioqp hexagon --out DIR          the paper's Fig. 2 experiment (JSON + two PNGs)
    prioqp <command> --help           every command's options

Bad arguments exit with status 2 and a one-line message on stderr, before any work starts.
Result files are written all or nothing (`prioqp_jax.outputs`): a failure while writing
them exits with status 1, Ctrl-C with 130, and either leaves the previous files as they were.
"""

from __future__ import annotations

import os
import sys

from prioqp_jax.cli.parser import build_parser
from prioqp_jax.distributed import available_cores


def _default_value_functions() -> str:
    try:
        from prioqp_jax.learning import pretrained_available
    except ImportError:
        return "analytic"
    return "learned" if pretrained_available() else "analytic"


def main(argv=None) -> int:
    """Parse `argv` (default: sys.argv[1:]), run the subcommand, return its exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in ("hexagon", "compare") and args.value_functions is None:
        args.value_functions = _default_value_functions()

    import jax

    from prioqp_jax.outputs import OutputWriteError

    # The experiments run in float64. A scoped switch, not global config: importing or
    # calling main() leaves the caller's JAX settings as they were.
    try:
        with jax.enable_x64(True):
            return int(args.func(args) or 0)
    except ValueError as e:
        print(f"prioqp: error: {e}", file=sys.stderr)
        return 2
    except OutputWriteError as e:
        # every command writes through prioqp_jax.outputs: the previous files are intact
        print(f"prioqp: error: {e} (no result file was replaced)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("prioqp: interrupted (result files are all new or all as they were)",
              file=sys.stderr)
        return 130


def compilation_cache_dir(environ, configured: str | None, enabled: bool) -> str | None:
    """The folder in which the console script keeps its compiled programs (JAX's
    persistent compilation cache), created if missing, or None to leave JAX's setting as
    it is.

    Every command compiles its programs when it starts (``prioqp montecarlo``'s rollout:
    20-40 s of XLA compilation on 2 cores); a later run of the same command at the same
    sizes loads them instead (``montecarlo --teams 500``: compiled in 26.8 s, then loaded in
    5.4 s). The folder is ``$XDG_CACHE_HOME/prioqp_jax/jax-compilation`` (``~/.cache``
    without ``XDG_CACHE_HOME``), a few MB per command and size. JAX's own settings win, as
    JAX read them (``configured``: ``jax.config.jax_compilation_cache_dir``, from
    ``JAX_COMPILATION_CACHE_DIR``; ``enabled``: ``jax.config.jax_enable_compilation_cache``,
    off with ``JAX_ENABLE_COMPILATION_CACHE=false``). A folder that cannot be created or
    written leaves the cache off.
    """
    if configured is not None or not enabled:
        return None
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    folder = os.path.join(base, "prioqp_jax", "jax-compilation")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


def cpu_device_flags(argv, environ, cores: int) -> str | None:
    """The ``XLA_FLAGS`` under which the console script runs ``argv``, or None to leave
    the environment as it is.

    ``prioqp montecarlo`` shards its teams over the devices, and on a CPU XLA makes one
    device for the whole machine unless told otherwise; one device per core runs every
    core's slice as its own program (10,000 teams on 2 cores: 1.8x the rate of one
    device). Only the console script can ask for that: XLA reads the flag when JAX first
    uses the CPU, which an importing program has usually done already. A device count
    already in ``XLA_FLAGS`` is kept; other commands run on one device.
    """
    flags = environ.get("XLA_FLAGS", "")
    if not argv or argv[0] != "montecarlo" or cores < 2 \
            or "xla_force_host_platform_device_count" in flags:
        return None
    return f"{flags} --xla_force_host_platform_device_count={int(cores)}".strip()


def console_main() -> None:
    """The `prioqp` console script: `main`, then exit with its status.

    After Ctrl-C the process ends at once (`os._exit`, streams flushed) instead of running
    the interpreter's shutdown: an XLA compilation or computation cut short by the
    interrupt can leave threads behind that crash that shutdown (a segmentation fault
    instead of exit status 130). The result files were already dealt with by then.
    """
    flags = cpu_device_flags(sys.argv[1:], os.environ, available_cores())
    if flags is not None:
        os.environ["XLA_FLAGS"] = flags
    # (JAX has read its environment on import, so its settings are read and the folder is
    # set through its API; the console script owns its process: importing prioqp_jax or
    # calling main() leaves JAX's settings as they were)
    import jax

    cache = compilation_cache_dir(os.environ, jax.config.jax_compilation_cache_dir,
                                  jax.config.jax_enable_compilation_cache)
    if cache is not None:
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.set_cache_dir(cache)
    try:
        code = main()
    except KeyboardInterrupt:  # before main's own handler was reached (e.g. imports)
        print("prioqp: interrupted (no result file was written)", file=sys.stderr)
        code = 130
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)

