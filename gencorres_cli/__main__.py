from gencorres.cli import main

main()
