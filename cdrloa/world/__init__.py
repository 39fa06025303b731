"""The world the vessel moves in, pure Python and numpy: scenarios and their files
(``scenario``), the layout generators and their certification (``layouts``), the path planner
(``planner``), obstacle geometry (``geometry``), the training curriculum's layouts
(``curriculum``) and the held-out scenario sets (``sets``)."""
