<!-- The cloud of the paper's Fig. 7: a procedural density grid (cloud.vol,
     written by `python scenes/cloud.py`) in the cube [-1, 1]^3 behind an
     index-matched (null) boundary, lit by a constant sky and a rectangular
     area light above it. Parameters: density (the extinction of a unit
     density), albedo, sky, light.
     With albedo 1 and light 0 the radiance is the sky's everywhere (exact). -->
<scene version="3.0.0">
    <default name="density" value="12"/>
    <default name="albedo" value="0.9"/>
    <default name="sky" value="0.3"/>
    <default name="light" value="4"/>
    <default name="spp" value="16"/>
    <default name="width" value="64"/>

    <emitter type="constant">
        <rgb name="radiance" value="$sky"/>
    </emitter>

    <medium type="heterogeneous" id="cloud">
        <volume type="gridvolume" name="sigma_t">
            <string name="filename" value="cloud.vol"/>
            <boolean name="use_grid_bbox" value="true"/>
            <string name="filter_type" value="nearest"/>
        </volume>
        <float name="scale" value="$density"/>
        <rgb name="albedo" value="$albedo"/>
        <phase type="isotropic"/>
    </medium>

    <shape type="cube" id="cloud_boundary">
        <bsdf type="null"/>
        <ref name="interior" id="cloud"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="1.5"/>
            <rotate x="1" angle="90"/>
            <translate y="3"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="$light"/>
        </emitter>
    </shape>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, 0.6, -3.4" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$width"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
