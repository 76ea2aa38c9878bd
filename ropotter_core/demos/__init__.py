"""ropotter_core.demos: the scripted bowl expert and the demonstration generator."""

from ropotter_core.demos.expert import BowlExpert, ExpertConfig, ExpertReport, ExpertStyle

__all__ = ["BowlExpert", "ExpertConfig", "ExpertReport", "ExpertStyle"]
