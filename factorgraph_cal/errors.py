"""Error and warning types of the estimation (the readers' own live with their readers: io.tables
SessionError, io.results ResultsError, io.atomic OutputPathError, sky.astrometry AstrometryError)."""


class CalibrationError(ValueError):
    """The session cannot be calibrated as asked (names the camera or frame and why)."""


class CalibrationWarning(UserWarning):
    """The calibration ran, but its result is suspect (says why and what to do)."""
