"""``python -m spotcli`` and the ``spotcli`` script: process set-up
(:mod:`spotcli.runtime`, before numpy is imported), then the command line."""


def main() -> None:
    from spotcli import runtime

    runtime.configure()
    from spotcli.cli import main as cli_main

    cli_main()


if __name__ == "__main__":
    main()
