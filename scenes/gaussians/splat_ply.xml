<!-- A 3DGS .ply rendered by gaussian_splat (exact, peak-ordered, see docs/rendering.md).
     physhead-mi render scenes/gaussians/splat_ply.xml -D ply=point_cloud.ply -D res=256
     Other keys: spp, fov, ox oy oz (camera position), tx ty tz (target), srgb (the file's colours
     are sRGB, as 3DGS training produces), extent (truncation in σ), k (pending hits per ray). -->
<scene version="3.0.0">
    <default name="ply" value="gaussians.ply"/>
    <default name="res" value="256"/>
    <default name="spp" value="1"/>
    <default name="fov" value="40"/>
    <default name="ox" value="0"/> <default name="oy" value="0"/> <default name="oz" value="0.6"/>
    <default name="tx" value="0"/> <default name="ty" value="0"/> <default name="tz" value="0"/>
    <default name="srgb" value="true"/>
    <default name="extent" value="3"/>
    <default name="k" value="8"/>

    <integrator type="gaussian_splat">
        <integer name="buffer_size" value="$k"/>
        <float name="min_transmittance" value="0.001"/>
        <rgb name="background" value="0, 0, 0"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <transform name="to_world">
            <lookat origin="$ox, $oy, $oz" target="$tx, $ty, $tz" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="gaussians" id="splats">
        <string name="filename" value="$ply"/>
        <boolean name="srgb" value="$srgb"/>
        <float name="extent" value="$extent"/>
    </shape>
</scene>
