<?xml version="1.0" encoding="UTF-8"?>
<!-- One lane each way, 3.5 m wide, speed limit 25 m/s (90 km/h). The ego drives on
     "eastbound"; netconvert (option opposites.guess) links the two lanes as opposite neighbours. -->
<edges>
    <edge id="eastbound" from="west_end" to="east_end" numLanes="1" speed="25.0" width="3.5"/>
    <edge id="westbound" from="east_end" to="west_end" numLanes="1" speed="25.0" width="3.5"/>
</edges>
