"""On-disk formats: scans (nerfstudio ``transforms.json``) and their ground truth."""
