from services.soak.cli import main

main()
