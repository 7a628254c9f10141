"""Analysis of calibrations: the virtual camera, the configuration study, evaluation against truth, Monte Carlo."""
