"""``python -m nli_coach``: the ``nli`` command line without the console script (what ``make demo`` runs)."""

from nli_coach.cli import main

if __name__ == "__main__":
    main()
