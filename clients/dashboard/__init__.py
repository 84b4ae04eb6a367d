"""Live web dashboard of the perception stream: a page fed from Zenoh over Server-Sent Events."""
