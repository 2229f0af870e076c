"""Stand-in for the authors' `data` package: only so that `vocab.pkl` pickles a `data.vocab.Vocab`."""
