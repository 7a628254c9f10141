"""Error and warning types of the estimation. Each other error type is defined once, with what raises
it: io.tables SessionError (and SessionWarning), io.results ResultsError, io.atomic OutputPathError,
sky.astrometry AstrometryError (and AstrometryWarning), simulation.simulate ConfigError (and
ConfigWarning), estimation.detections OutputError, runs.engines EngineError; all are ValueErrors, and
``fgcal`` answers each with one line and exit 2 (cli.main)."""


class CalibrationError(ValueError):
    """The session cannot be calibrated as asked (names the camera or frame and why)."""


class CalibrationWarning(UserWarning):
    """The calibration ran, but its result is suspect (says why and what to do)."""


class IndeterminateError(ValueError):
    """The linearized system is singular near ``key`` (a variable no factor determines)."""

    def __init__(self, key: int | None, message: str):
        super().__init__(message)
        self.key = key
