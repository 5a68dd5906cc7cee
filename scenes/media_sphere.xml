<!-- The media exact check: a closed sphere of radius 1 emitting Le inward
     (flip_normals: the normal points in, so the medium inside is the
     sphere's "exterior" in Mitsuba's convention), walls of reflectance rho
     (0: black), filled with a homogeneous isotropic medium.
     Exact answers: albedo 1 and rho 0: L = Le everywhere, for any sigma_t;
     albedo 1 and rho < 1: L = Le / (1 - rho) (the furnace). -->
<scene version="3.0.0">
    <default name="sigma_t" value="2.0"/>
    <default name="albedo" value="1.0"/>
    <default name="rho" value="0.0"/>
    <default name="Le" value="1.0"/>

    <medium type="homogeneous" id="fog">
        <float name="sigma_t" value="$sigma_t"/>
        <rgb name="albedo" value="$albedo"/>
        <phase type="isotropic"/>
    </medium>

    <shape type="sphere" id="walls">
        <boolean name="flip_normals" value="true"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="$rho"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="$Le"/>
        </emitter>
        <ref name="exterior" id="fog"/>
    </shape>

    <!-- The sensor sits in the medium (for volpath). -->
    <sensor type="perspective">
        <ref name="medium" id="fog"/>
        <float name="fov" value="90"/>
        <transform name="to_world">
            <lookat origin="0, 0, -0.6" target="0, 0, 1" up="0, 1, 0"/>
        </transform>
        <film type="hdrfilm">
            <integer name="width" value="16"/>
            <integer name="height" value="16"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
