"""Feature fields: density, colour and distilled teacher features over 3D space."""
