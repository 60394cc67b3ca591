"""The avatar: its folder (the contract between fitting and animation) and its animation."""
