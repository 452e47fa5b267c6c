"""The reference model of issue #18: its data, training, evaluation and model card (scripts)."""
