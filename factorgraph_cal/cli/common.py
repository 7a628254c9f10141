"""What every command shares: exit codes, progress, output notes, terminal-safe printing."""

from __future__ import annotations

import sys
import unicodedata

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def printable(text: str) -> str:
    """``text`` with terminal control characters (ESC, BEL, CR, …; text from input can carry them) shown
    as escapes instead of acting on the terminal; newlines and tabs kept."""
    return "".join(c if c in "\n\t" or (unicodedata.category(c) not in ("Cc", "Cf") or c == "\u200d")
                   else f"\\x{ord(c):02x}" if ord(c) < 256 else f"\\u{ord(c):04x}" for c in str(text))


def _print_warning(message, category, filename, lineno, file=None, line=None):
    print(printable(f"fgcal: warning: {' '.join(str(message).split())}"), file=sys.stderr)


def _say(args):
    return ((lambda m: None) if getattr(args, "quiet", False)  # names from input may carry control characters
            else (lambda m: print(printable(f"fgcal: {m}"), file=sys.stderr)))


def _kept_note(od, say) -> None:
    if od.kept:
        say(f"{od.path}: kept what is not this output's ({', '.join(od.kept[:5])}{' …' if len(od.kept) > 5 else ''})")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"
