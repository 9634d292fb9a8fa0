from munin_cli.cli import main

main()
