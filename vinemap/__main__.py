from vinemap.cli import main

main(prog_name="vinemap")
