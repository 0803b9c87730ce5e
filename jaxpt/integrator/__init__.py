"""The pass: its static configuration, the pool's lane state, the wavefront stages and the
``lax.while_loop`` that runs them (``wavefront``)."""
