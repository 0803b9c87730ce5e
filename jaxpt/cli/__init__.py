"""The ``jaxpt`` command line (``main``), a thin shell over the public API."""
