from spotcli.cli import main

main()
