"""The run modes: each takes a validated Config and does one job."""
