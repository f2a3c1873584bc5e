"""Network building blocks: layers (MLP, CNN encoder/decoder, block GRU) and distributions."""
