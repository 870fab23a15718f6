"""The cell as a system service: python -m app serve (under systemd), its control socket and python -m app ctl."""
