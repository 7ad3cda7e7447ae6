"""Training data: the mesh tokenizer, the dataset build and its shards."""
