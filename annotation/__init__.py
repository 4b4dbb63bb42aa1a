"""nli-coach annotation: label utterances with the taxonomy, measure agreement, export gold."""
