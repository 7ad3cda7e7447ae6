from cityweaver.cli import main

main()
