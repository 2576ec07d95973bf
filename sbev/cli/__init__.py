"""The ``sbev`` command."""
