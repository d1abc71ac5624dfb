from tecctl.cli import main

main()
