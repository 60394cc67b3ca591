"""Example external programs for the ``command`` remover (run as separate processes)."""
