"""``python -m app``: start the BOFR Inspect desktop application."""
import sys

from app.main import main

if __name__ == "__main__":  # not when a spawned worker process re-imports the main module
    sys.exit(main())
