"""The live viser dashboard of a testudo run (see dashboard/app.py)."""

from dashboard.app import DashboardApp as DashboardApp
from dashboard.controls import Controls as Controls
from dashboard.controls import dos_label as dos_label
from dashboard.source import fetch_scenario as fetch_scenario
from dashboard.store import LiveStore as LiveStore
from dashboard.store import Snapshot as Snapshot
