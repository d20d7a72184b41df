from gencorres_cli.cli import main

main()
