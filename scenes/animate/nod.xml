<!-- A nod (±15°, 0.8 s).
     Run: physhead-mi animate scenes/animate/nod.xml -D avatar=AVATAR (options: out folder, preview for a quick look) -->
<scene version="3.0.0">
    <default name="avatar" value="out/avatar"/>
    <default name="frames" value="48"/>
    <default name="fps" value="24"/>
    <default name="res" value="256"/>
    <default name="spp" value="1"/>
    <default name="guides" value="300"/>
    <default name="seed" value="0"/>

    <animation>
        <string name="avatar" value="$avatar"/>
        <integer name="frames" value="$frames"/>
        <float name="fps" value="$fps"/>
        <integer name="res" value="$res"/>
        <integer name="spp" value="$spp"/>
        <integer name="seed" value="$seed"/>
        <boolean name="rigid_baseline" value="false"/>
        <motion type="procedural">
            <string name="motion" value="nod"/>
            <float name="amplitude_deg" value="15"/>
            <float name="period" value="0.8"/>
        </motion>
        <camera type="orbit"><float name="radius" value="1.0"/><float name="azimuth_deg" value="60"/></camera>
    </animation>
    <!-- the simulator's own block (docs/simulation.md): only the effects declared here are simulated;
         the avatar's strands, its FLAME head and the sequence's skull motion replace
         <groom>, <head> and <motion> -->
    <simulation type="xpbd">
        <integer name="substeps" value="4"/>
        <integer name="iterations" value="3"/>
        <guides type="fps">
            <integer name="count" value="$guides"/>
            <integer name="k" value="10"/>
        </guides>
        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="bending"><float name="compliance" value="1e-3"/></effect>
        <effect type="shape">
            <float name="compliance" value="1e-4"/>
            <float name="extent" value="0.25"/>
        </effect>
        <effect type="damping"><float name="rate" value="1.0"/></effect>
        <effect type="drag"><float name="coefficient" value="0.3"/></effect>
        <effect type="collision">
            <float name="thickness" value="0.001"/>
            <float name="friction" value="0.2"/>
            <collider type="sdf"><integer name="resolution" value="64"/></collider>
        </effect>
    </simulation>
</scene>
