<?xml version="1.0" encoding="UTF-8"?>
<!-- Straight two-lane rural road along the world x axis. The nodes lie on the centre line
     (y = 0); netconvert places each edge's single lane to the right of its direction of
     travel, so the eastbound lane centre ends up at y = -lane_width/2 and the westbound one
     at y = +lane_width/2. Rebuild road.net.xml with `python sumo_scenarios/build_net.py`. -->
<nodes>
    <node id="west_end" x="0.0" y="0.0" type="dead_end"/>
    <node id="east_end" x="3000.0" y="0.0" type="dead_end"/>
</nodes>
