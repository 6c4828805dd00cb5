"""Where embedding runs: ``local`` (DataLoader workers + this process) or ``ray`` (a Ray cluster)."""

ENGINES = ("local", "ray")

__all__ = ["ENGINES"]
