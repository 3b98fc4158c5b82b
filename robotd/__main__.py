from robotd.cli import run

run()
