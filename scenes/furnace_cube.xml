<?xml version="1.0" encoding="utf-8"?>
<!-- The closed furnace: the inside of a cube (normals flipped inward, one
     sided) with uniform emission Le = 1 and uniform reflectance $rho. Every
     point then has radiance L = Le / (1 - rho) exactly. Load with
     mi.load_file("scenes/furnace_cube.xml", rho=0.99). -->
<scene version="3.0.0">
    <default name="rho" value="0.9"/>
    <default name="le" value="1"/>

    <integrator type="stochastic_iteration"/>

    <shape type="cube" id="furnace">
        <boolean name="flip_normals" value="true"/>
        <bsdf type="diffuse" id="wall">
            <rgb name="reflectance" value="$rho"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="$le"/>
        </emitter>
    </shape>

    <sensor type="perspective">
        <float name="fov" value="90"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0" target="0, 0, -1" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="4"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="32"/>
            <integer name="height" value="32"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
