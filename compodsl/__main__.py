from compodsl.cli import run

run()
