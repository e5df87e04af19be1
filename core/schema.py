"""``hevo schema``: the JSON Schema of a campaign spec, with every installed plugin's config."""

from __future__ import annotations

from typing import Any

from .plugins import registry
from .spec import KIND_OF_SECTION, CampaignSpec


def spec_schema() -> dict[str, Any]:
    schema = CampaignSpec.model_json_schema()
    reg = registry()
    for section, kind in KIND_OF_SECTION.items():
        variants = []
        for name in reg.names(kind):
            cls = reg.get(kind, name)
            sub = cls.Config.model_json_schema()
            sub.setdefault("properties", {})["type"] = {"const": name}
            sub["required"] = ["type", *sub.get("required", [])]
            sub["additionalProperties"] = False
            sub["title"] = f"{section}: {name}"
            schema.setdefault("$defs", {}).update(sub.pop("$defs", {}))
            variants.append(sub)
        schema["properties"][section] = {"oneOf": variants,
                                         "description": f"The {section} plugin and its config."}
    schema.get("$defs", {}).pop("PluginSection", None)
    return schema
