"""Progress bars for every long operation (rich), quiet when output is not a terminal unless asked."""
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class NoProgress:
    """Stands in for the progress bar where none is wanted (quiet runs, non-main DDP ranks)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def add_task(self, *a, **k):
        return None

    def update(self, *a, **k):
        pass

    def advance(self, *a, **k):
        pass

    def remove_task(self, *a):
        pass


def progress(enabled: bool = True) -> "Progress | NoProgress":
    if not enabled:
        return NoProgress()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[status]}"), transient=False)


def track(items, description: str):
    items = list(items)
    with progress() as p:
        task = p.add_task(description, total=len(items), status="")
        for x in items:
            yield x
            p.advance(task)
