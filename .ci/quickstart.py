"""Prints the command lines of the README's `## Quick start` fenced bash block, one per line."""

import sys
from pathlib import Path


def quickstart_commands(readme: str) -> list[str]:
    lines = readme.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "## Quick start")
    except StopIteration:
        raise SystemExit("README has no '## Quick start' heading")
    fence = next(i for i in range(start + 1, len(lines)) if lines[i].strip().startswith("```bash"))
    end = next(i for i in range(fence + 1, len(lines)) if lines[i].strip() == "```")
    return [line.strip() for line in lines[fence + 1:end] if line.strip() and not line.strip().startswith("#")]


if __name__ == "__main__":
    for command in quickstart_commands(Path(sys.argv[1]).read_text()):
        print(command)
