"""``python -m spotcli`` and the ``spotcli`` script: process set-up
(:mod:`spotcli.runtime`, before numpy is imported), then the command line, then a
quick exit."""


def main() -> None:
    from spotcli import runtime

    runtime.hold_gc()  # until the frame loop starts (or the command, without one)
    runtime.configure()
    from spotcli.cli import main as cli_main

    try:
        cli_main()
    except SystemExit as exc:
        _leave(exc.code)
    _leave(0)


def _leave(code) -> None:
    """End the process without the interpreter's teardown, which spends ~0.3 s freeing
    numba's and LLVM's state after every run: the atexit handlers run, stdout and
    stderr are flushed, then ``os._exit``. Every file the commands write is closed
    (and replaced atomically) before they return, so nothing is left to flush."""
    import atexit
    import os
    import sys

    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed, exit status 1
        print(code, file=sys.stderr)
        code = 1
    run = getattr(atexit, "_run_exitfuncs", None)
    if run is None:  # pragma: no cover - not CPython: the normal exit
        sys.exit(code)
    run()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say
            pass
    os._exit(code)


if __name__ == "__main__":
    main()
