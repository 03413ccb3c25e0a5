"""What every importer of a policy trained elsewhere shares: the refusal and the command-line guard.

An importer (:mod:`abp_train.import_lerobot`, :mod:`abp_train.import_official`) either writes a whole
package and prints one summary line, or prints one error line and exits 1 with nothing written; a
failure nobody foresaw is still one line, never a traceback, because the importer runs user-supplied
checkpoints and code.
"""

from __future__ import annotations

import logging
import sys
import warnings
from collections.abc import Callable

#: Loggers of the dynamo ONNX exporter that report every op schema without annotations and every fold
#: they skip: not the user's news.
EXPORTER_LOGGERS = ("torch.onnx", "torch.onnx._internal.exporter._schemas", "onnxscript")


class ImportRefused(Exception):
    """An input the importer cannot serve faithfully; the message is the one line the CLI prints."""


def run_import(prog: str, source: object, do_import: Callable[[], str]) -> int:
    """Runs ``do_import`` (which returns the summary to print) as the CLI ``prog`` importing ``source``.

    Returns the exit status: 0 after the summary; 1 after one ``prog: ...`` line on stderr when the input
    is refused (:class:`ImportRefused`) or anything else fails.
    """
    for name in EXPORTER_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", category=FutureWarning)
    try:
        print(do_import())
    except ImportRefused as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - the last guard: one line, never a traceback
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"{prog}: unexpected {type(e).__name__} while importing {source}: {first}", file=sys.stderr)
        return 1
    return 0
