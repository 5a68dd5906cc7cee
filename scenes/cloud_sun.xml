<!-- The cloud of cloud.xml in the sun: the same procedural density grid
     (cloud.vol) in the cube [-1, 1]^3 behind an index-matched (null)
     boundary, now with a Henyey-Greenstein phase function, lit by a
     directional sun behind the cloud (it shines towards the camera, so
     forward scattering brightens the cloud's thin parts) and a constant sky.
     The sun is a delta emitter: stochastic iteration takes it in as
     first-shot light scattered once into the voxels by shadow rays through
     the medium (si_mitsuba.transport.first_shot). Parameters: density (the
     extinction of a unit density), albedo, g (the HG asymmetry), sun (its
     irradiance), sx, sy, sz (the direction it shines in), sky. -->
<scene version="3.0.0">
    <default name="density" value="12"/>
    <default name="albedo" value="0.9"/>
    <default name="sky" value="0.1"/>
    <default name="sun" value="3"/>
    <default name="g" value="0.6"/>
    <default name="sx" value="0.3"/>
    <default name="sy" value="-0.6"/>
    <default name="sz" value="-1"/>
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
        <phase type="hg">
            <float name="g" value="$g"/>
        </phase>
    </medium>

    <shape type="cube" id="cloud_boundary">
        <bsdf type="null"/>
        <ref name="interior" id="cloud"/>
    </shape>

    <emitter type="directional" id="sun">
        <vector name="direction" value="$sx, $sy, $sz"/>
        <rgb name="irradiance" value="$sun"/>
    </emitter>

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
