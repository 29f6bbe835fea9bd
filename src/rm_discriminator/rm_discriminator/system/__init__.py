"""The orchestrator behind run_system.py: run configuration, hosts, processes and supervision."""
