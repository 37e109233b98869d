"""Daemon life: signals, sd_notify, the watchdog heartbeat, the state directory,
checkpoints and the status file, and the supervisor that every real-time mode
runs under. The modes never touch the operating system themselves."""

from .notify import Notifier
from .state import CheckpointMismatch, StateDir, config_digest, read_status
from .supervisor import Service, Supervisor

__all__ = ["CheckpointMismatch", "Notifier", "Service", "StateDir", "Supervisor",
           "config_digest", "read_status"]
