"""Dense 2D teachers: MaskCLIP (ViT, ResNet), DINO, the sim-oracle, and field baselines."""
