"""Parts the fields are built from: input encodings (hash grids, frequencies), heads (an encoding and an
MLP), and ray sampling and volume rendering of packed samples."""
