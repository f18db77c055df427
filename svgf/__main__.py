from svgf.cli import main

main()
