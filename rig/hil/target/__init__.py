"""The HIL target: the simulated rig behind the wire protocol (``rig serve``)."""
