"""The ``cdstraj`` command: argument parsing only; the work lives in the library.

:func:`main` parses the arguments (:func:`~cdstraj_jax.cli_parser.build_parser`), runs the
subcommand's ``cmd_*`` function (:mod:`cdstraj_jax.cli_commands`: one library call and its
printout) and turns every expected failure into one stderr line and an exit status: 2 for bad
input or a failed write, 1 for a diverged model or a dead worker, 130 for an interrupt and
128 + the signal for a termination.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from concurrent.futures.process import BrokenProcessPool

from cdstraj_jax.cli_commands import strict_json
from cdstraj_jax.cli_parser import build_parser
from cdstraj_jax.errors import InputError, Terminated, TrainingDiverged

__all__ = ["build_parser", "main", "strict_json"]


def _terminate(signum, frame):
    raise Terminated(128 + signum)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # A repair a reader makes (a dropped duplicate row, a speed taken from positions) is one
    # stderr line in the same form as an error.
    logging.basicConfig(format=f"cdstraj {args.command}: warning: %(message)s")
    # A terminated command cleans up as an interrupted one does (`train` checkpoints first:
    # it installs its own handler while it trains).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        code = args.func(args)
    except KeyboardInterrupt:
        print(f"cdstraj {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"cdstraj {args.command}: terminated", file=sys.stderr)
        return e.code
    except InputError as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileExistsError as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a permission: nothing is half-written (io.atomic_*)
        where = f"{e.filename}: " if e.filename else ""
        print(f"cdstraj {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except BrokenProcessPool:
        print(
            f"cdstraj {args.command}: error: a worker process died (out of memory?); "
            "nothing was written",
            file=sys.stderr,
        )
        return 1
    except TrainingDiverged as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 1
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return code or 0


if __name__ == "__main__":
    sys.exit(main())
