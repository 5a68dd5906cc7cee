<?xml version="1.0" encoding="utf-8"?>
<!-- A closed bright interior: a room (the inside of a cube, normals flipped
     inward, one sided) with walls of reflectance $rho (default 0.85), a small
     area light just below the ceiling facing down (4 % of the ceiling's
     width squared, radiance $le) and a box (reflectance 0.8) standing on the floor as
     an occluder. No opening: no light leaves, so the light stays for about
     1 / (1 - rho) bounces and the answer is far from L_0 = Le; the ambient
     start is near it but not exact (the walls are not uniformly lit). No
     closed form: the reference is a long run.
     mi.load_file("scenes/closed_room.xml", rho=0.85). -->
<scene version="3.0.0">
    <default name="rho" value="0.85"/>
    <default name="le" value="20"/>

    <integrator type="stochastic_iteration"/>

    <bsdf type="diffuse" id="wall">
        <rgb name="reflectance" value="$rho"/>
    </bsdf>
    <!-- The box has a reflectance of its own: with the walls' BSDF Mitsuba
         would merge the two cubes into one mesh and refuse (one has flipped
         normals). -->
    <bsdf type="diffuse" id="box">
        <rgb name="reflectance" value="0.8"/>
    </bsdf>
    <bsdf type="diffuse" id="black">
        <rgb name="reflectance" value="0"/>
    </bsdf>

    <shape type="cube" id="room">
        <boolean name="flip_normals" value="true"/>
        <ref id="wall"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.2" y="0.2"/>
            <rotate x="1" angle="90"/>
            <translate y="0.98"/>
        </transform>
        <ref id="black"/>
        <emitter type="area">
            <rgb name="radiance" value="$le"/>
        </emitter>
    </shape>

    <shape type="cube" id="occluder">
        <transform name="to_world">
            <scale x="0.3" y="0.45" z="0.3"/>
            <translate x="0.35" y="-0.54" z="-0.2"/>
        </transform>
        <ref id="box"/>
    </shape>

    <sensor type="perspective">
        <float name="fov" value="80"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0.95" target="0, -0.1, -1" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="64"/>
            <integer name="height" value="64"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
