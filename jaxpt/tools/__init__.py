"""Measurement tools beside the core, which never imports them: ``bench`` (throughput,
compile time, time to an error), ``peer_mitsuba`` (Mitsuba 3 as the peer renderer) and
``check`` (the stability battery)."""
