"""The adaptive fixed-time NN law (Entropy 2022, 24(5), 737): step terms, reference, gain rules."""
