"""The live viser dashboard of a testudo run (see testudo.dashboard.app)."""

from testudo.dashboard.app import DashboardApp as DashboardApp
from testudo.dashboard.controls import Controls as Controls
from testudo.dashboard.controls import dos_label as dos_label
from testudo.dashboard.store import LiveStore as LiveStore
from testudo.dashboard.store import Snapshot as Snapshot
from testudo.dashboard.timing import TimingTally as TimingTally
from testudo.dashboard.timing import TimingView as TimingView
