"""Oracle perception: the simulator's instance masks and parent receptacles, as a real model would answer
(label, box, mask, a workspace name), with seeded noise for robustness studies (``perception``, ``config``)."""
