"""The stream: the wire codec and the replay publisher."""
