<!-- Two diffuse spheres under a constant environment: the smallest scene that exercises the
     render path. `physhead-mi render scenes/basic/spheres.xml -D res=64 -D spp=16` -->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="albedo" value="0.6"/>

    <integrator type="path">
        <integer name="max_depth" value="4"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="0, 0.1, 1.0" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
        </film>
    </sensor>

    <shape type="sphere">
        <point name="center" value="-0.09, 0, 0"/>
        <float name="radius" value="0.08"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="$albedo, 0.3, 0.2"/></bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" value="0.09, 0, 0"/>
        <float name="radius" value="0.08"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.2, 0.3, $albedo"/></bsdf>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="1.0"/>
    </emitter>
</scene>
