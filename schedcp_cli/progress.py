"""Progress reporting that stage functions accept without depending on the terminal.

A stage calls ``task = progress.add(description, total)`` and then ``progress.advance(task, n, **fields)``; the CLI
passes a :class:`RichProgress`, tests and library users get :class:`NullProgress` by default.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class NullProgress:
    def add(self, description: str, total: float | None) -> int:
        return 0

    def advance(self, task: int, n: float = 1, **fields: Any) -> None:
        pass

    def update(self, task: int, **fields: Any) -> None:
        pass

    def log(self, message: str) -> None:
        pass

    def __enter__(self) -> NullProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass


class RichProgress(NullProgress):
    """A rich progress display: bar, count, rate/extra fields, elapsed and ETA."""

    def __init__(self, console: Console | None = None, transient: bool = False):
        self.progress = Progress(
            TextColumn("[bold blue]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=console,
            transient=transient,
        )

    def add(self, description: str, total: float | None) -> int:
        return self.progress.add_task(description, total=total, info="")

    def advance(self, task: int, n: float = 1, **fields: Any) -> None:
        self.progress.update(TaskID(task), advance=n, **self._fields(fields))

    def update(self, task: int, **fields: Any) -> None:
        self.progress.update(TaskID(task), **self._fields(fields))

    def log(self, message: str) -> None:
        self.progress.console.print(message)

    @staticmethod
    def _fields(fields: dict[str, Any]) -> dict[str, Any]:
        if not fields:
            return {}
        info = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
        return {"info": info}

    def __enter__(self) -> RichProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)
