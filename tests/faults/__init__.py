"""The fault matrix of docs/safety.md, one end-to-end test per fault (emulator + daemon)."""
