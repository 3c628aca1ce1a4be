"""Training: triplets with NetVLAD-style hard-negative mining, L = L_triplet + L_cls (Sec. III-E)."""
