"""FiftyOne as the exports start it: no usage tracking, quiet logs, a one-line error when it is not installed or its
database does not start, and its App served on a loopback address only.

FiftyOne keeps its datasets in a MongoDB it starts itself (`mongod` from the `fiftyone.db` package, under
`FIFTYONE_DATABASE_DIR`, default `~/.fiftyone/var/lib/mongo`); the App is a web server of its own, started by
`fo.launch_app` in a child process that ends with this one.
"""

from __future__ import annotations

import contextlib
import logging
import os
from types import ModuleType

from mpi_data.errors import UserError, require

LOOPBACK = "127.0.0.1"


class FiftyOneUnavailable(UserError):
    """FiftyOne is installed but its database or its App does not start."""


def import_fiftyone(needed_by: str) -> ModuleType:
    """`fiftyone`, imported with usage tracking off (`FIFTYONE_DO_NOT_TRACK`, read by the library, its App server
    and the App in the browser) and its own info logs (a banner, progress lines) quiet; `MissingExtra` naming the
    `view` extra when it is not installed."""
    os.environ["FIFTYONE_DO_NOT_TRACK"] = "true"
    os.environ.setdefault("FIFTYONE_SHOW_PROGRESS_BARS", "false")
    (fo,) = require("view", "fiftyone", needed_by=needed_by)
    fo.config.do_not_track = True
    logging.getLogger("fiftyone").setLevel(logging.WARNING)
    logging.getLogger("fiftyone.core.odm.database").addFilter(_oldest_mongodb)
    return fo


def _oldest_mongodb(record: logging.LogRecord) -> bool:
    """Drops FiftyOne's warning that MongoDB 6 is the oldest it supports: the lock's mongod is 6.0.5, the newest
    that comes as a wheel (the `view-db` extra), and the warning would print on every command."""
    return "oldest supported major version of MongoDB" not in record.getMessage()


@contextlib.contextmanager
def database(fo: ModuleType):
    """Runs its block with FiftyOne's database up: a start that fails is one line naming the database folder."""
    try:
        yield
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - FiftyOne's service errors have no common base of their own
        if type(e).__module__.startswith(("fiftyone.core.service", "pymongo")):
            where = fo.config.database_dir
            raise FiftyOneUnavailable(f"FiftyOne's database did not start ({type(e).__name__}: "
                                      f"{str(e).splitlines()[0][:200] if str(e) else ''}); its log is under "
                                      f"{where}/log") from e
        raise


def launch(fo: ModuleType, name: str, port: int):
    """The FiftyOne App on dataset `name`, served on 127.0.0.1:PORT (never on another interface): its Session and
    the address that opens the dataset."""
    with database(fo):
        dataset = fo.load_dataset(name)
        try:
            session = fo.launch_app(dataset, port=port, address=LOOPBACK, remote=True, auto=False)
        except OSError as e:
            raise FiftyOneUnavailable(f"the FiftyOne App cannot listen on {LOOPBACK}:{port} ({e.strerror or e}): "
                                      "pick another --port") from None
    return session, f"http://{LOOPBACK}:{port}/datasets/{dataset.slug}"
