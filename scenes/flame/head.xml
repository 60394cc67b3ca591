<!-- The bundled FLAME-compatible head posed by scene values, lit by an environment and a sun.
     `physhead-mi render scenes/flame/head.xml -D res=256 -D spp=64`
     Posing: -D expression="0, 1.5" (smile 0, brow raise 1, eye close 2, …; docs/flame.md),
     -D jaw="0.2, 0, 0", -D model=path/to/generic_model.pkl. The gradient tests use prb with a
     loss on the forehead only (no visibility edges there); set -D integrator=prb_projective
     for silhouette gradients. -->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="prb"/>
    <default name="model" value="bundled"/>
    <default name="shape" value="0"/>
    <default name="expression" value="0"/>
    <default name="rotation" value="0, 0, 0"/>
    <default name="jaw" value="0, 0, 0"/>
    <default name="eyes" value="0, 0, 0, 0, 0, 0"/>
    <default name="ambient" value="0.35"/>
    <default name="max_depth" value="3"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="0, 0.03, 0.6" target="0, 0.0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="gaussian"/>
            <boolean name="sample_border" value="true"/>
        </film>
    </sensor>

    <shape type="flame" id="head">
        <string name="model" value="$model"/>
        <string name="shape" value="$shape"/>
        <string name="expression" value="$expression"/>
        <string name="rotation" value="$rotation"/>
        <string name="jaw_pose" value="$jaw"/>
        <string name="eyes_pose" value="$eyes"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.72, 0.52, 0.42"/>
        </bsdf>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="$ambient"/>
    </emitter>
    <emitter type="directional">
        <vector name="direction" value="-0.4, -0.5, -1"/>
        <rgb name="irradiance" value="2.5"/>
    </emitter>
</scene>
