from hevo.core import Pose, Toolbox, ToolError, ToolResult


def build_tools(controls, params):
    box = Toolbox()

    @box.tool
    def locate(name: str) -> ToolResult:
        """Centre of an object's points."""
        pts = controls.object_points(name)
        c = [float(v) for v in pts.mean(axis=0)]
        return ToolResult(text=f"{name} at {c}", data={"center": c})

    @box.tool
    def move_to(x: float, y: float, z: float) -> ToolResult:
        """Move the gripper to (x, y, z) metres."""
        here = controls.robot_pose().pos
        dist = sum((a - b) ** 2 for a, b in zip((x, y, z), here, strict=True)) ** 0.5
        if dist > params["max_move_m"]:
            raise ToolError(f"move of {dist:.2f} m exceeds max_move_m={params['max_move_m']}")
        controls.set_target(Pose((x, y, z)))
        fb = controls.execute()
        return ToolResult(text=f"reached={fb.reached} holding={fb.holding}", data=fb.to_dict())

    @box.tool
    def grip(close: bool) -> str:
        """Close (true) or open (false) the gripper."""
        controls.set_gripper(close)
        fb = controls.execute()
        return f"holding={fb.holding}"

    @box.tool
    def end() -> ToolResult:
        """End the episode."""
        return ToolResult(text="episode ended", done=True)

    return box
