"""nli-coach corpus: the shipped instruction corpus and the session -> utterance-dataset pipeline."""
