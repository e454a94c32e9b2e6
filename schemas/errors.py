"""One exception type for bad input, rendered as one line that says where and what."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input: names the file, topic, frame and/or key, and what was wrong.

    The CLI prints ``str(error)`` as a single line and exits with code 2 (no traceback unless
    ``--debug``). Raise it from anywhere that reads user-provided data.
    """

    def __init__(
        self,
        what: str,
        *,
        file: str | Path | None = None,
        topic: str | None = None,
        frame: int | None = None,
        key: str | None = None,
    ) -> None:
        self.what = what
        self.file = str(file) if file is not None else None
        self.topic = topic
        self.frame = frame
        self.key = key
        super().__init__(str(self))

    def __str__(self) -> str:
        where = []
        if self.file is not None:
            where.append(self.file)
        if self.topic is not None:
            where.append(f"topic {self.topic}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.key is not None:
            where.append(f"key {self.key}")
        prefix = ", ".join(where)
        return f"{prefix}: {self.what}" if prefix else self.what
