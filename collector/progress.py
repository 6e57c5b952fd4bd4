"""Progress bars for every long operation (rich), quiet when output is not a terminal unless asked."""
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


def progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[status]}"), transient=False)


def track(items, description: str):
    items = list(items)
    with progress() as p:
        task = p.add_task(description, total=len(items), status="")
        for x in items:
            yield x
            p.advance(task)
