<!-- The same strands as Mitsuba linear curves with the `hair` BSDF, path traced: the reference
     render of the very geometry strands_splat.xml draws with Gaussians. The curve file
     (x y z r per line, blank line between strands) comes from
     physhead_mi.hair.curves.write_curve_file(path, strands, radius):
     `physhead-mi render scenes/hair/strands_path.xml -D curves=my_hair.txt` -->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="curves" value="strands.txt"/>
    <default name="curve_type" value="linearcurve"/>
    <default name="eumelanin" value="1.3"/>
    <default name="pheomelanin" value="0.2"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0.6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="$curve_type" id="hair_curves">
        <string name="filename" value="$curves"/>
        <bsdf type="hair">
            <float name="eumelanin" value="$eumelanin"/>
            <float name="pheomelanin" value="$pheomelanin"/>
        </bsdf>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="1.0"/>
    </emitter>
</scene>
