"""Errors raised by the plant library."""


class CaseError(ValueError):
    """A case file or case dictionary is invalid. The message names the field path and the value."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}")


class SimulationDiverged(RuntimeError):
    """Integration failed: reports the time and the variable that went bad instead of returning NaN."""

    def __init__(self, t_s: float, variable: str, value: float, reason: str = "diverged"):
        self.t_s = t_s
        self.variable = variable
        self.value = value
        super().__init__(f"simulation {reason} at t = {t_s:.6f} s: {variable} = {value!r}")
