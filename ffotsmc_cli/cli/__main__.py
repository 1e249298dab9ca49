from ffotsmc_cli.cli.app import main

main()
