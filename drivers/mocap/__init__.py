"""Motion capture: NatNet codec and NatNet→Zenoh relay, Zenoh subscriber backend."""
