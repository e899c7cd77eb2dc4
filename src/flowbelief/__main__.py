from flowbelief.cli import main

main()
