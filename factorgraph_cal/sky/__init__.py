"""The sky: the star catalog and the astrometry that carries it to apparent ENU directions."""
