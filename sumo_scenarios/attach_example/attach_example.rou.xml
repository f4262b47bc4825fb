<?xml version="1.0" encoding="UTF-8"?>
<!-- A user's own traffic on the shipped straight road (../road.net.xml): flows of cars both
     ways, a slow truck, and the vehicle "ego" that `overtake attach` hands to the planner.
     Everything here is plain SUMO; nothing in it knows about the planner.

     The cars' speed factor is capped at 1.0 (they drive at most the 25 m/s limit), the speed
     the planner assumes for an oncoming car it cannot see yet. lcOpposite="0": SUMO's own
     cars do not overtake through the opposite lane (they would follow the ego into it). -->
<routes>
    <vType id="car" vClass="passenger" length="4.5" width="1.8" speedFactor="normc(0.85,0.05,0.7,1.0)"
           lcOpposite="0" color="0.7,0.7,0.7"/>
    <vType id="truck" vClass="truck" length="12.0" width="2.5" maxSpeed="12.0" sigma="0"
           lcOpposite="0" color="1,0.8,0"/>
    <!-- the planner takes its footprint (4.8 m x 1.9 m) and desired speed (the lower of its
         maxSpeed and the lane limit) from here -->
    <vType id="car_ego" vClass="passenger" length="4.8" width="1.9" maxSpeed="25.0"
           color="0,0.6,1"/>

    <route id="east" edges="eastbound"/>
    <route id="west" edges="westbound"/>

    <!-- oncoming traffic from the start, so that it fills the road before the ego departs -->
    <flow id="west" type="car" route="west" begin="0" end="3600" vehsPerHour="300"
          departSpeed="max"/>
    <!-- same-direction traffic before the truck and after the ego -->
    <flow id="east_early" type="car" route="east" begin="0" end="80" vehsPerHour="200"
          departSpeed="max"/>
    <vehicle id="truck" type="truck" route="east" depart="90" departSpeed="max"/>
    <vehicle id="ego" type="car_ego" route="east" depart="100" departSpeed="max"/>
    <flow id="east_late" type="car" route="east" begin="105" end="3600" vehsPerHour="200"
          departSpeed="max"/>
</routes>
