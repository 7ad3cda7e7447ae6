from cityweaver.cli import entry

entry()
