"""The run-directory format, written once and read once.

log.csv (``log``), manifest.json and metrics.json as typed records (``records``), the directory itself
(``directory``), and the one reader (``reader``, and ``run_data`` for what a report measures).
"""

from cfdeploy.record.directory import RUN_FORMAT, check_format, check_out_dir, claim_run_dir, new_run_dir, read_json, write_json
from cfdeploy.record.log import LogTable, LogWriter, parse_header, read_log, read_table
from cfdeploy.record.reader import RunDirectory, read_run
from cfdeploy.record.records import REAL_KINDS, RUN_KINDS, Manifest, Metrics

__all__ = [
    "REAL_KINDS", "RUN_FORMAT", "RUN_KINDS", "LogTable", "LogWriter", "Manifest", "Metrics", "RunDirectory", "check_format",
    "check_out_dir", "claim_run_dir", "new_run_dir", "parse_header", "read_json", "read_log", "read_run", "read_table",
    "write_json",
]
