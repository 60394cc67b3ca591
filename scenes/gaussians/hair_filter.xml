<!-- Strand Gaussians (a 3DGS .ply of thin segments) with the pixel-footprint filter on, and the
     alpha / depth / per-layer coverage AOVs; the face layer is a second .ply.
     physhead-mi render scenes/gaussians/hair_filter.xml -D hair=hair.ply -D face=face.ply
     Keys: res, spp, fov, footprint (filter std in pixels), filter (true/false). -->
<scene version="3.0.0">
    <default name="hair" value="hair.ply"/>
    <default name="face" value="face.ply"/>
    <default name="res" value="256"/>
    <default name="spp" value="1"/>
    <default name="fov" value="30"/>
    <default name="footprint" value="0.5"/>
    <default name="filter" value="true"/>

    <integrator type="gaussian_splat">
        <boolean name="aovs" value="true"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0.6" target="0, -0.03, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="gaussians" id="face">
        <string name="filename" value="$face"/>
    </shape>
    <shape type="gaussians" id="hair">
        <string name="filename" value="$hair"/>
        <boolean name="footprint_filter" value="$filter"/>
        <float name="footprint_scale" value="$footprint"/>
    </shape>
</scene>
