"""Raw frames: star detection and identification."""
