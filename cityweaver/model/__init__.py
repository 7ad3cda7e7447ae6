"""Tokenizer, transformer, image encoders, training loop and sampler.

Kept free of imports so that ``cityweaver.data.tokenizer`` (numpy only) loads without torch.
"""
