"""The apps' link over Zenoh: messages, their key layout and wire encodings (apart from the CAN
protocol in :mod:`thmas_hil.protocol`)."""
