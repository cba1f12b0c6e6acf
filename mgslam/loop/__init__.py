"""Loop closure: keyframe embeddings, candidate search, two-view verification, loop batches."""
