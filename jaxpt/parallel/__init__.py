"""Rendering on several devices or hosts (``distributed``: samples split by pass, one image
reduction per pass) and on several CPU worker processes (``workers``)."""
