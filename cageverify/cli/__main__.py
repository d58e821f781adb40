"""``python -m cageverify.cli``: the console script (how ``report recheck`` re-runs a record)."""

from cageverify.cli import main

if __name__ == "__main__":  # not in a campaign's spawned worker, which imports this as __mp_main__
    main()
