"""The ``gmld`` command line: one command per stage; heavy imports inside the commands."""
