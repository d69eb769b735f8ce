"""A dependency-free progress bar for terminals, notebooks and logs."""

import sys
import time
from typing import Any


class ProgressBar:
    """``[#####.....] 30/60  2.1 it/s  loss=1.2e+02`` on one line.

    In a terminal or a Jupyter notebook the line is redrawn in place (carriage
    return); in a plain log (not a tty, no kernel) one line is written every tenth of
    the run, so CI logs stay short. `enabled=False` writes nothing.
    """

    def __init__(
        self, total: int, enabled: bool = True, stream: Any = None, width: int = 24
    ):
        self.total, self.enabled, self.width = total, enabled, width
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", lambda: False)()
        # A notebook's stderr is ipykernel's OutStream, which honours "\r".
        kernel = type(self.stream).__module__.startswith("ipykernel")
        self.inplace = isatty or kernel
        self.every = max(1, total // 10)
        self.start = time.perf_counter()

    def update(self, done: int, **fields: Any) -> None:
        if not self.enabled:
            return
        if not self.inplace and done % self.every and done != self.total:
            return
        filled = int(self.width * done / max(self.total, 1))
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        text = " ".join(f"{k}={v:.4g}" for k, v in fields.items())
        line = (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} "
            f"{rate:.2f} it/s {text}"
        )
        end = "" if self.inplace else "\n"
        self.stream.write(("\r" if self.inplace else "") + line + end)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.inplace:
            self.stream.write("\n")
            self.stream.flush()
