"""The SQLite logbook: schema and migrations, the single writer thread, read connections."""

from logbook.db import Logbook, LogbookError, connect, open_database
from logbook.schema import MIGRATIONS, migrate
from logbook.settings import LogbookSettings

__all__ = ["MIGRATIONS", "Logbook", "LogbookError", "LogbookSettings", "connect", "migrate", "open_database"]
